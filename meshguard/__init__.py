"""MeshGuard: active cancellation of gear-mesh vibration and gear condition monitoring.

One import name for the whole product. The checkout's top-level folders are its parts:
``common/`` is :mod:`meshguard.common` (the physics, DSP, control and monitoring as pure code,
the wire format and the transport, each layer a subpackage) and ``services/`` is
:mod:`meshguard.services` (one package per process, and the ``meshguard`` command). In the
checkout ``meshguard/common`` and ``meshguard/services`` are links to those folders; the wheel
holds them as real folders, with ``deploy/``'s run-time files as package data.
"""

__version__ = "0.1.0"
