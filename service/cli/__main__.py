"""`python -m fieldloc.service.cli ARGS`: the CLI as the console script runs it (how fieldloc starts its children)."""

from fieldloc.service.cli import main

main()
