import sys

from sprayswarm.process import hard_exit

from . import figure_worker

args = sys.argv[1:]
warm = None
try:
    # before this process imports the rest: `sim`'s and `run`'s figure renderers, then `run`'s warm
    # agent host and bridge (in that order: a renderer forked after them would hold their pipes)
    figure_worker.fork_early(args)
    if args[:1] == ["run"]:
        from . import warm

        warm.start_early(args)

    from .cli import main  # noqa: E402 - after them, on purpose

    code = main()
except KeyboardInterrupt:  # Ctrl-C in the imports, before main() installs its handlers
    print("interrupted", file=sys.stderr)
    code = 130
finally:  # what was started for a `sim` or `run` that never ran (a usage error)
    figure_worker.discard_early()
    if warm is not None:
        warm.discard_early()
hard_exit(code)
