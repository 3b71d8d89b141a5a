"""MeshGuard's library: everything a service wires to the bus, as layers (top imports bottom).

``sources`` · ``transport``
    sensor nodes (plant, replays, live DAQ); zenoh, connecting, credentials
``config``
    the deployment's TOML, loaded once into frozen, validated objects
``monitoring`` · ``control``
    the monitor's and the controller's/allocator's judgement, pure
``dsp`` · ``model``
    signal processing; the gear's physics
``wire``
    keys, messages, health, sensor layout, run files

:mod:`~meshguard.common.arrays` (array types) and :mod:`~meshguard.common.errors` sit beside
them. The layers contract in ``pyproject.toml`` checks the order.
"""
