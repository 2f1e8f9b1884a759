"""`python -m services.discriminator`: the discriminator service on its own (see services/run/serve.py)."""

import sys

from services.run.serve import main

sys.exit(main("discriminator"))
