"""`python -m services.learner`: the learner service on its own (see services/run/serve.py)."""

import sys

from services.run.serve import main

sys.exit(main("learner"))
