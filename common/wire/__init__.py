"""What crosses a process boundary: key expressions, every message type with its validation
(``docs/wire-format.md``), health counters, the sensor layout consumers read rows by, and run
files (MCAP recordings of the bus)."""
