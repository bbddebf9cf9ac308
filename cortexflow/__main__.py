"""``python -m cortexflow`` runs the ``cortexflow`` command."""
import sys

from .app.cli import main

sys.exit(main())
