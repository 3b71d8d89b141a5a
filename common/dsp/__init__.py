"""Signal processing on revolutions: assembling them from sample blocks, order tracking (whole
records and streaming), the time-frequency distributions (eqs 5.1–5.8) and the gear condition
indicators. Pure functions and state-in/state-out objects on numpy arrays."""
