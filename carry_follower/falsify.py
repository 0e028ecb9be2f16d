"""``python -m carry_follower.falsify``: the command line of
:mod:`carry_follower.analysis.falsify`, kept at its first name; importing this
module gives that one."""

import sys

from .analysis.falsify import main

if __name__ == "__main__":
    sys.exit(main())
else:
    sys.modules[__name__] = sys.modules["carry_follower.analysis.falsify"]
