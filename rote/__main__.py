import sys

from rote.apps.cli import main

sys.exit(main())
