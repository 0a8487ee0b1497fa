"""Sub-commands of the `rote` CLI, one module each (see rote/apps/cli.py)."""
