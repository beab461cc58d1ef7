"""`python -m gammapilot` (and `torchrun -m gammapilot`): the gammapilot command."""

import sys

from gammapilot.cli import main

if __name__ == "__main__":
    sys.exit(main())
