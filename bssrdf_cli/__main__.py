"""python -m bssrdf_cli: the same as the bssrdf command."""

import sys

from .main import main

sys.exit(main())
