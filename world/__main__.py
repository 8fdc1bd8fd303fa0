"""`python -m world`: the world process (see world/node.py)."""

from world.node import main

raise SystemExit(main())
