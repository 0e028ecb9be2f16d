"""``python -m carry_follower.clairvoyant``: the command line of
:mod:`carry_follower.analysis.clairvoyant`, kept at its first name; importing this
module gives that one."""

import sys

from .analysis.clairvoyant import main

if __name__ == "__main__":
    sys.exit(main())
else:
    sys.modules[__name__] = sys.modules["carry_follower.analysis.clairvoyant"]
