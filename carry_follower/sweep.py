"""``python -m carry_follower.sweep``: the command line of
:mod:`carry_follower.analysis.sweep`, kept at its first name; importing this
module gives that one."""

import sys

from .analysis.sweep import main

if __name__ == "__main__":
    sys.exit(main())
else:
    sys.modules[__name__] = sys.modules["carry_follower.analysis.sweep"]
