"""The console scripts' entry points (``mcnn``, ``mcnn-render``), kept free of imports.

Importing torch and numba takes seconds; a Ctrl-C in those seconds would print a
traceback of the import machinery. So a one-line interrupt handler is installed here,
before anything heavy is imported; it ends the process at once (``os._exit``: an
exception raised inside a half-done import of a C extension can turn into another error).
It stays until ``run_main`` starts, which installs Python's own handler again and
reports a later Ctrl-C itself.
"""

import os
import signal
import sys

INTERRUPTED = 130  # 128 + SIGINT, as a shell reports it (mcnn.cli_args.INTERRUPTED)


def _interrupted_while_starting(prog: str):
    def handler(signum, frame):
        print(f"\n{prog}: interrupted while starting; nothing was done", file=sys.stderr, flush=True)
        os._exit(INTERRUPTED)

    return handler


def _run(prog: str, module: str) -> int:
    signal.signal(signal.SIGINT, _interrupted_while_starting(prog))  # until run_main starts
    import importlib

    return importlib.import_module(module).main()


def mcnn() -> int:
    """``mcnn``: ``mcnn.cli.main``."""
    return _run("mcnn", "mcnn.cli")


def mcnn_render() -> int:
    """``mcnn-render``: ``rendering.cli.main``."""
    return _run("mcnn-render", "rendering.cli")
