import signal
import sys

# Ctrl-C in the imports, before main() installs its handlers, is noted and acted on once they are
# done: raised in them, a library may swallow it (pydantic-core turned one into a SchemaError of
# the mission schema, a traceback and exit 1). A second Ctrl-C kills at once.
_early_sigint: list[int] = []


def _note_sigint(signum, frame) -> None:
    _early_sigint.append(signum)
    signal.signal(signal.SIGINT, signal.SIG_DFL)


_default_sigint = signal.signal(signal.SIGINT, _note_sigint)

from sprayswarm.process import hard_exit  # noqa: E402 - after the handler, on purpose

from . import figure_worker  # noqa: E402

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

    signal.signal(signal.SIGINT, _default_sigint)  # (first: a Ctrl-C from now on raises as before)
    if _early_sigint:
        raise KeyboardInterrupt
    code = main()
except KeyboardInterrupt:  # Ctrl-C in the imports (noted above), or before main() installs its handlers
    print("interrupted", file=sys.stderr)
    code = 130
finally:  # what was started for a `sim` or `run` that never ran (a usage error)
    figure_worker.discard_early()
    if warm is not None:
        warm.discard_early()
hard_exit(code)
