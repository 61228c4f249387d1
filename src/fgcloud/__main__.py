"""``python -m fgcloud`` runs the command line."""

from fgcloud.cli.main import main

main()
