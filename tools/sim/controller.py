"""The controller and smooth references now live onboard, in :mod:`frontend.controller`; this module
re-exports them for the simulator (scenario flights on truth, ``relnav fly``)."""

from frontend.controller import *  # noqa: F401,F403
from frontend.controller import __all__  # noqa: F401
