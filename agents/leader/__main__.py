"""`python -m agents.leader`: the leader process (see agents/leader/node.py)."""

from agents.leader.node import main

raise SystemExit(main())
