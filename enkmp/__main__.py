"""`python -m enkmp`: hands over to the command line, the layer above this package (`enkmp_cli`).

An entry point only: `import enkmp` never loads this file and no module imports it, so the
harness does not depend on the command line (tests/test_layers.py holds both).
"""
import sys

from enkmp_cli import main

sys.exit(main())
