"""``python -m carry_follower.feasibility``: the command line of
:mod:`carry_follower.analysis.feasibility`, kept at its first name; importing this
module gives that one."""

import sys

from .analysis.feasibility import main

if __name__ == "__main__":
    sys.exit(main())
else:
    sys.modules[__name__] = sys.modules["carry_follower.analysis.feasibility"]
