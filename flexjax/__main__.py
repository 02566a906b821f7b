"""``python -m flexjax``: the ``flexjax`` command (:func:`flexjax.cli.main`), for environments
where the console script is not on PATH."""

import sys

from flexjax.cli import main

sys.exit(main())
