"""`python -m guardian.audit SCENARIO --trials N --out DIR`."""

import sys

from guardian.audit.campaign import main

sys.exit(main())
