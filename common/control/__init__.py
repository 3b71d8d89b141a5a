"""Control as pure code: the adaptive harmonic controller (eqs 4.1–4.5), its modes, the secondary
path probe, the allocation of the secondary force to three actuators (eqs 3.4–3.11) with limits,
the allocator's command watchdog and the sensor node's drive schedule."""
