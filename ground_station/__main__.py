import sys

from sprayswarm.process import hard_exit

from .figure_worker import discard_early, fork_early

fork_early(sys.argv[1:])  # `sim`'s figure renderers start importing matplotlib before this process imports the rest

from .cli import main  # noqa: E402 - after the fork, on purpose

try:
    code = main()
finally:
    discard_early()  # the renderers forked for a `sim` that never ran (a usage error)
hard_exit(code)
