"""``python -m torchrl_safetraj``: the ``safetraj`` command."""

import sys

from torchrl_safetraj.cli import main

if __name__ == "__main__":
    sys.exit(main())
