"""The gear and its instruments as physics: periodic mesh stiffness, the one-degree-of-freedom
mesh model integrated with RK4, the actuators' geometry, the accelerometers, offline simulation
and the report's closed forms (report §2, §3, §6). Imports nothing of MeshGuard's but
:mod:`meshguard.common.arrays`."""
