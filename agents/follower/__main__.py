"""`python -m agents.follower --id N`: a follower process (see agents/follower/node.py)."""

from agents.follower.node import main

raise SystemExit(main())
