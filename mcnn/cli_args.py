"""argparse helpers shared by the ``mcnn`` and ``mcnn-render`` console scripts.

Defaults are stated once, where the library states them (a config dataclass or a
function's signature), and the parser reads them from there. Only the console
scripts import this module; the library never parses argv.
"""

from __future__ import annotations

import argparse
import dataclasses
import inspect
import os
import shlex
import signal
import sys
import threading
from contextlib import contextmanager
from pathlib import Path


def default_of(source, name: str):
    """The default of ``name``: a field of a config dataclass or a parameter of a callable."""
    if dataclasses.is_dataclass(source):
        fields = {f.name: f for f in dataclasses.fields(source)}
        if name not in fields:
            raise KeyError(f"{source.__name__} has no field {name!r}")
        f = fields[name]
        return f.default if f.default is not dataclasses.MISSING else f.default_factory()
    default = inspect.signature(source).parameters[name].default
    if default is inspect.Parameter.empty:
        raise KeyError(f"{source.__qualname__}'s parameter {name!r} has no default")
    return default


def add_default_argument(
    p: argparse.ArgumentParser, flag: str, source, name: str | None = None, help: str = "", **kw
) -> None:
    """``p.add_argument(flag, ...)`` with the default of ``source``'s ``name``.

    ``name`` defaults to the flag without dashes (``--max-depth`` -> ``max_depth``);
    the type is the default's unless ``type`` is given; the help ends with the default.
    """
    name = name or flag.lstrip("-").replace("-", "_")
    default = default_of(source, name)
    if "type" not in kw and "action" not in kw and isinstance(default, (int, float, str)):
        kw["type"] = type(default)
    if isinstance(default, bool) and "action" not in kw:
        raise TypeError(f"{flag}: a bool default needs an explicit action")
    shown = ",".join(map(str, default)) if isinstance(default, (tuple, list)) else default
    p.add_argument(flag, default=default, help=f"{help} (default {shown})".strip(), **kw)


def _number_tuple(text: str, cast, what: str, example: str) -> tuple:
    try:
        values = tuple(cast(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"{text!r}: expected comma-separated {what}s, e.g. {example}"
        ) from None
    if not values:
        raise argparse.ArgumentTypeError(f"{text!r}: expected at least one {what}")
    return values


def int_tuple(text: str) -> tuple[int, ...]:
    """Comma-separated integers, e.g. ``784,300,10``."""
    return _number_tuple(text, int, "integer", "784,300,10")


def float_tuple(text: str) -> tuple[float, ...]:
    """Comma-separated numbers, e.g. ``5,15,45``."""
    return _number_tuple(text, float, "number", "5,15,45")


def seed_arg(text: str) -> int:
    """A seed: an integer in [0, 2^63) (torch generators hold 64-bit seeds)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected an integer seed") from None
    if not 0 <= value < 2**63:
        raise argparse.ArgumentTypeError(f"{text}: a seed must lie in [0, 2^63)")
    return value


def nonnegative_int(text: str) -> int:
    """An integer >= 0."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected an integer >= 0") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text}: expected an integer >= 0")
    return value


def positive_int(text: str) -> int:
    """An integer >= 1 (every refusal names the same bound)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected an integer >= 1") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text}: expected an integer >= 1")
    return value


RESULTS_DIR = "runs"  # where a benchmark writes unless its --out names another folder


def add_results_out(p: argparse.ArgumentParser, product: str, default: str) -> None:
    """--out and --overwrite of a command that writes ``product`` (its JSON) and companions.

    One rule for every such command (``run_main`` applies it before the command runs): an
    --out that holds ``product`` from an earlier run is refused unless --resume (where the
    command has it) or --overwrite. The default folder is under ``runs/``, never the
    committed ``benchmarks/``: replacing a committed result takes ``--out benchmarks
    --overwrite``.
    """
    p.add_argument(
        "--out",
        default=f"{RESULTS_DIR}/{default}",
        help=f"folder for {product} and its CSV and PNG (default {RESULTS_DIR}/{default}; the committed "
        "results are in benchmarks/: --out benchmarks --overwrite replaces them)",
    )
    p.add_argument("--overwrite", action="store_true", help=f"replace the {product} already in --out")
    p.set_defaults(out_product=product)


def check_results_out(args) -> None:
    """Refuse, before any work, an --out that holds the command's results (``add_results_out``)."""
    product = getattr(args, "out_product", None)
    if product is not None:
        from mcnn.files import check_output_dir

        check_output_dir(args.out, product, resume=getattr(args, "resume", False), overwrite=args.overwrite)
        _check_writable(Path(args.out), product)


def _check_writable(folder: Path, product: str) -> None:
    """The results can be written where the command will write them (hours of training
    must not end in a permission error): the folder (or the one it will be made in) takes
    a new file, and an earlier ``product`` there is a file that can be replaced."""
    existing = folder
    while not existing.exists() and existing.parent != existing:
        existing = existing.parent
    if not os.access(existing, os.W_OK | os.X_OK):
        raise ValueError(f"--out {folder}: {existing} is not writable; choose another --out")
    result = folder / product
    if result.exists() and (result.is_dir() or not os.access(result, os.W_OK)):
        raise ValueError(f"--out {folder}: {result} cannot be replaced (not a writable file); fix it first")


def add_distributed_arguments(p: argparse.ArgumentParser) -> None:
    """--nproc, --timeout and --threads of a command that runs across processes."""
    from mcnn.distributed import DEFAULT_TIMEOUT

    p.set_defaults(distributed=True)  # main() starts the ranks (run_ranks) before the command runs
    p.add_argument(
        "--nproc",
        type=positive_int,
        default=1,
        help="local processes (ranks, gloo on 127.0.0.1); under torchrun leave it out, torchrun "
        "starts the ranks (default 1)",
    )
    p.add_argument(
        "--timeout",
        type=float,
        default=DEFAULT_TIMEOUT,
        help=f"seconds a rank waits for the others before the run stops (default {DEFAULT_TIMEOUT:g})",
    )
    p.add_argument(
        "--threads",
        type=positive_int,
        default=None,
        help="torch threads per rank (default: the cores shared evenly by the ranks)",
    )


def run_ranks(args, argv, main) -> int | None:
    """Start ``args.nproc`` ranks that each run ``main(argv)`` when this process is not one
    already; returns the exit status then, or None to go on in this process."""
    import os

    from mcnn.distributed import env_int, spawn

    inside = os.environ.get("WORLD_SIZE")
    if inside is not None:
        if args.nproc not in (1, env_int("WORLD_SIZE", 1)):  # names a value that is no integer
            raise ValueError(
                f"--nproc {args.nproc} inside a world of {inside} ranks (torchrun already started "
                "them): leave --nproc out under torchrun"
            )
        return None
    if args.nproc == 1:
        return None
    spawn(args.nproc, main, argv)
    return 0


def command_line(prog: str, argv) -> str:
    """The command as a user would type it again (shell-quoted)."""
    return " ".join([prog] + [shlex.quote(a) for a in argv])


def _subcommand_parser(parser: argparse.ArgumentParser, argv: list[str]) -> argparse.ArgumentParser:
    """The innermost (sub)command parser that ``argv`` selects (``mcnn-render bench guiding``)."""
    while True:
        actions = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
        choice = next((i for i, a in enumerate(argv) if actions and a in actions[0].choices), None)
        if choice is None:
            return parser
        parser, argv = actions[0].choices[argv[choice]], argv[choice + 1 :]


def _refuse_unknown(parser: argparse.ArgumentParser, argv: list[str], unknown: list[str]) -> None:
    """Report unknown arguments against the subcommand they were given to, with the closest
    valid option (argparse reports them against the top-level usage, without one)."""
    import difflib

    sub = _subcommand_parser(parser, argv)
    options = [o for a in sub._actions for o in a.option_strings if o.startswith("--")]
    hints = []
    for arg in unknown:
        close = difflib.get_close_matches(arg.split("=", 1)[0], options, n=1, cutoff=0.6)
        hints.append(f"{arg} (did you mean {close[0]}?)" if close else arg)
    sub.error(f"unrecognized arguments: {' '.join(hints)}")


@contextmanager
def stop_on_signals():
    """A ``threading.Event`` that the first SIGINT (Ctrl-C) or SIGTERM sets instead of
    raising, so a progressive command ends its work in order and keeps what it has; a
    second signal raises KeyboardInterrupt at once. The handlers before it are restored
    when the block ends. Outside the main thread (where signals cannot be handled) the
    event is never set."""
    stop = threading.Event()
    if threading.current_thread() is not threading.main_thread():
        yield stop
        return

    def handler(signum, frame):
        if stop.is_set():
            raise KeyboardInterrupt
        stop.set()
        print(
            f"\n{signal.Signals(signum).name}: stopping after the passes in flight (again to stop at once)",
            file=sys.stderr,
            flush=True,
        )

    previous = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stop
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


INTERRUPTED = 130  # exit status after Ctrl-C, as a shell reports a SIGINT


def run_main(prog: str, parser: argparse.ArgumentParser, argv, main) -> int:
    """The body of both console scripts' ``main``: parse ``argv``, start the ranks of a
    distributed command (``run_ranks``), run the subcommand; bad input, a full disk or a
    failed run (ValueError, OSError, RuntimeError) is one line on stderr naming the
    subcommand (and rank) and exit status 2; Ctrl-C is one line and status 130 (128 +
    SIGINT); programming errors propagate."""
    if threading.current_thread() is threading.main_thread():  # Ctrl-C is reported below from here on
        signal.signal(signal.SIGINT, signal.default_int_handler)  # (mcnn_entry's start-up handler ends)
    argv = sys.argv[1:] if argv is None else list(argv)
    args, unknown = parser.parse_known_args(argv)
    if unknown:
        _refuse_unknown(parser, argv, unknown)
    args.command_line = command_line(prog, argv)
    try:
        check_results_out(args)
        if getattr(args, "distributed", False) and (status := run_ranks(args, argv, main)) is not None:
            return status
        return args.func(args)
    except (ValueError, OSError, RuntimeError) as err:
        rank = os.environ.get("RANK")
        where = f" (rank {rank})" if rank is not None and os.environ.get("WORLD_SIZE", "1") != "1" else ""
        print(f"{prog} {args.command}: error{where}: {err}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # Ctrl-C: one line, no traceback, the shell's status for SIGINT
        print(
            f"\n{prog} {args.command}: interrupted; what was finished is kept (every output is written "
            "whole or not at all), rerun with --resume where the command has it",
            file=sys.stderr,
        )
        return INTERRUPTED
