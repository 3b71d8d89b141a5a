"""Sensor nodes: the simulated gear, recordings brought to the angle domain, and live DAQ
devices, all behind one ``SensorNode`` interface; their pacing and the gear built from a
deployment's configuration."""
