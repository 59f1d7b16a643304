"""The console scripts' entry points (``mcnn``, ``mcnn-render``), kept free of imports.

Importing torch and numba takes seconds; a Ctrl-C in those seconds would print a
traceback of the import machinery. So the one-line interrupt handler is installed here,
before anything heavy is imported, and ``run_main`` keeps the same behaviour later.
"""

import signal
import sys

INTERRUPTED = 130  # 128 + SIGINT, as a shell reports it (mcnn.cli_args.INTERRUPTED)


def _interrupted_while_starting(prog: str):
    def handler(signum, frame):
        print(f"\n{prog}: interrupted while starting; nothing was done", file=sys.stderr, flush=True)
        sys.exit(INTERRUPTED)

    return handler


def _run(prog: str, module: str) -> int:
    previous = signal.signal(signal.SIGINT, _interrupted_while_starting(prog))
    import importlib

    main = importlib.import_module(module).main
    signal.signal(signal.SIGINT, previous)  # from here on run_main reports Ctrl-C itself
    return main()


def mcnn() -> int:
    """``mcnn``: ``mcnn.cli.main``."""
    return _run("mcnn", "mcnn.cli")


def mcnn_render() -> int:
    """``mcnn-render``: ``rendering.cli.main``."""
    return _run("mcnn-render", "rendering.cli")
