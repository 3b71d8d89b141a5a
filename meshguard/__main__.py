"""``python -P -m meshguard ...`` is the ``meshguard`` command (how ``up`` starts its children)."""

from meshguard.services.cli import main

raise SystemExit(main())
