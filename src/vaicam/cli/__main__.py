"""``python -m vaicam.cli ...`` = ``vaicam ...``."""

import sys

from vaicam.cli import main

sys.exit(main())
