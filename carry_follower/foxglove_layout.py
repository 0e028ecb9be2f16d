"""``python -m carry_follower.foxglove_layout``: the command line of
:mod:`carry_follower.io.foxglove_layout`, kept at its first name; importing this
module gives that one."""

import sys

from .io.foxglove_layout import main

if __name__ == "__main__":
    sys.exit(main())
else:
    sys.modules[__name__] = sys.modules["carry_follower.io.foxglove_layout"]
