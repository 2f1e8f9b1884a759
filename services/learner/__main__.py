"""`python -m services.learner`: the learner service on its own (see services/common/serve.py)."""

import sys

from services.common.serve import main

sys.exit(main("learner"))
