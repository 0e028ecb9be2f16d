"""``python -m carry_follower.sim``: the command line of
:mod:`carry_follower.simulation.sim`, kept at its first name; importing this
module gives that one."""

import sys

from .simulation.sim import main

if __name__ == "__main__":
    sys.exit(main())
else:
    sys.modules[__name__] = sys.modules["carry_follower.simulation.sim"]
