"""`python -m agents …`: the same as the `agents` command (how the supervisor starts its children)."""

from agents.apps.cli import main

main()
