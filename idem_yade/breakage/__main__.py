"""``python3 -m idem_yade.breakage --demo out.png``: the fracture demo figure (:mod:`idem_yade.results.fracture_demo`)."""

import sys

from ..results.fracture_demo import main

sys.exit(main())
