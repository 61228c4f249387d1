"""``python -m fgcloud`` runs the command line."""

from fgcloud.cli.app import main

main()
