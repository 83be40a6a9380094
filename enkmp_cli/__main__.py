"""`python -m enkmp_cli`: the `enkmp` command line."""
import sys

from . import main

sys.exit(main())
