"""``python -m carry_follower.compare_worlds``: the command line of
:mod:`carry_follower.analysis.worlds`; importing this module gives that
one."""

import sys

from .analysis.worlds import main

if __name__ == "__main__":
    sys.exit(main())
else:
    sys.modules[__name__] = sys.modules["carry_follower.analysis.worlds"]
