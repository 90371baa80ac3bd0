"""The `vogs-cp` command line: a thin dispatcher to the subcommands' own modules.

Each subcommand module exposes ``add_arguments(parser)`` and ``main(args) -> int``; it is imported
only when its subcommand runs, so `vogs-cp --help` stays fast.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import os
import sys

from vogs_cp import __version__
from vogs_cp.errors import VogsCpError
from vogs_cp.lifeline import die_with_parent, stacks_on_sigusr1

COMMANDS: dict[str, tuple[str, str]] = {
    "run": ("vogs_cp.agents.cli.run", "replay a scenario as live agents (broker + one process per CAV)"),
    "agent": ("vogs_cp.agents.cli.agent", "one vehicle process (normally started by `run`)"),
    "broker": ("vogs_cp.broker.cli", "the Zenoh router and V2X channel process"),
    "generate": ("vogs_cp.scenarios.synth.cli", "write a synthetic town in the OPV2V on-disk format"),
    "inspect": ("vogs_cp.scenarios.inspect_cli", "summarise an OPV2V / Semantic-OPV2V dataset folder"),
    "train": ("vogs_cp.agents.cli.train", "train the vision encoder or the cross-agent fusion"),
    "eval": ("vogs_cp.agents.cli.eval", "evaluate single, zero-shot, naive and learned fusion"),
    "sweep": ("vogs_cp.agents.cli.sweep", "grid of virtual-clock runs over budgets, codecs, channels"),
    "view": ("vogs_cp.agents.cli.view", "open a saved Rerun recording of a run"),
    "report": ("vogs_cp.agents.cli.report", "plot finished runs per frame and compare them (table, HTML page)"),
}


# Commands whose process ends without the interpreter's teardown (``entry``): a run's processes.
FAST_EXIT = frozenset({"run", "agent", "broker", "sweep"})


def _usage() -> str:
    width = max(len(name) for name in COMMANDS)
    lines = [f"usage: vogs-cp COMMAND [options]   (vogs-cp {__version__})", "", "commands:"]
    lines += [f"  {name:<{width}}  {text}" for name, (_, text) in COMMANDS.items()]
    lines += ["", "`vogs-cp COMMAND --help` shows the options of one command."]
    return "\n".join(lines)


def emit(text: str = "", *, end: str = "\n") -> None:
    """A command's result on stdout (what users and scripts read; logs and progress go to stderr). The
    subcommands write their results only through this."""
    print(text, end=end, flush=True)


def tell(text: str) -> None:
    """A stage of a long command on stderr, for the person at the terminal (not a result, not a log line)."""
    print(text, file=sys.stderr, flush=True)


def main(argv: list[str] | None = None) -> int:
    die_with_parent()
    stacks_on_sigusr1()
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv:
        print(f"vogs-cp: error: no command given\n\n{_usage()}", file=sys.stderr)
        return 2
    if argv[0] in ("-h", "--help"):
        print(_usage())
        return 0
    if argv[0] == "--version":
        print(__version__)
        return 0
    name = argv[0]
    if name not in COMMANDS:
        print(f"vogs-cp: error: unknown command {name!r}\n\n{_usage()}", file=sys.stderr)
        return 2
    module_name, text = COMMANDS[name]
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name != module_name:
            raise
        print(f"vogs-cp {name}: this command is not available in this build", file=sys.stderr)
        return 2
    # allow_abbrev off: `--frame 2` must not silently mean `--frames 2`
    parser = argparse.ArgumentParser(prog=f"vogs-cp {name}", description=text, allow_abbrev=False)
    module.add_arguments(parser)
    args = parser.parse_args(argv[1:])
    logging.basicConfig(
        level=getattr(args, "log_level", "INFO"),
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    try:
        return int(module.main(args) or 0)
    except VogsCpError as exc:
        print(f"vogs-cp {name}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"vogs-cp {name}: interrupted", file=sys.stderr)
        return 130


def entry() -> None:
    """The process entry point (the `vogs-cp` script, `python -m vogs_cp`): ``main``, then exit. A run's
    processes (FAST_EXIT) leave without the interpreter's teardown, which takes torch and rerun about a
    second per process (five processes a run): what they write is closed and flushed by then, and only
    the log handlers and the standard streams are flushed here."""
    run_and_exit(sys.argv[1:])


def run_and_exit(argv: list[str]) -> None:
    """``main(argv)``, then exit with its code (``entry``; a forked agent, agents/launch/forked.py)."""
    code = main(argv)
    if argv and argv[0] in FAST_EXIT:
        logging.shutdown()
        for stream in (sys.stdout, sys.stderr):
            try:
                stream.flush()
            except (OSError, ValueError):
                pass
        os._exit(code)
    raise SystemExit(code)
