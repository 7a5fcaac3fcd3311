"""``python -m estimator_svc``: the ``estimator-svc`` command."""

import sys

from estimator_svc.apps.cli import main

sys.exit(main())
