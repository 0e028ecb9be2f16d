"""``python -m carry_follower.reproduce``: the command line of
:mod:`carry_follower.analysis.reproduce`, kept at its first name; importing this
module gives that one."""

import sys

from .analysis.reproduce import main

if __name__ == "__main__":
    sys.exit(main())
else:
    sys.modules[__name__] = sys.modules["carry_follower.analysis.reproduce"]
