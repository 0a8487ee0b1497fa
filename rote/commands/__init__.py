"""Sub-commands of the `rote` CLI, one module each (see rote/cli.py)."""
