"""``deepracing`` entry point.

Each role owns its subcommands in a ``cli`` module exposing ``register(subparsers)``; a subcommand
sets ``func`` (returning an exit code). Modules are imported lazily, so ``deepracing agent`` never
imports torch. A user mistake raises ``protocol.errors.UsageError`` and prints one line, not a traceback.
"""

from __future__ import annotations

import argparse
import importlib
import signal
import sys

from protocol.errors import UsageError

# subcommand → module that registers it. Only modules that exist are offered.
COMMANDS: dict[str, str] = {
    "demo": "launcher.demo",
    "router": "launcher.router",
    "certs": "launcher.certs",
    "calibrate": "launcher.calibrate",
    "predict": "launcher.predict",
    "sim": "simulator.cli",
    "agent": "capture_agent.cli",
    "record": "capture_agent.cli",
    "replay": "capture_agent.cli",
    "latency": "capture_agent.cli",
    "server": "inference_server.cli",
    "controller": "controller.cli",
    "collect": "training.cli",
    "label": "training.cli",
    "dagger": "training.cli",
    "train": "training.cli",
    "export": "training.cli",
    "evaluate-openloop": "evaluation.cli",
    "evaluate-closedloop": "evaluation.cli",
    "telemetry": "protocol.f1.cli",
}


def _available_modules() -> list[str]:
    seen: list[str] = []
    for module in COMMANDS.values():
        if module not in seen and importlib.util.find_spec(module.rsplit(".", 1)[0]) is not None:
            try:
                if importlib.util.find_spec(module) is not None:
                    seen.append(module)
            except ModuleNotFoundError:
                continue
    return seen


class Parser(argparse.ArgumentParser):
    """argparse with its errors on one line: a bad flag reads like every other user mistake."""

    def error(self, message: str):  # argparse's own prints the whole usage block first
        self.exit(2, f"{self.prog}: error: {' '.join(message.split())} (see {self.prog} --help)\n")


_OPTION_MODELS = ("Config", "Options", "Settings")


def user_error(exc: BaseException) -> str | None:
    """The one-line message for an exception that is a user mistake; None for a bug (keeps its traceback).

    Input files that are not what they claim (a capture, a recording) raise their module's own
    error; a module that was never imported cannot have raised it, so nothing is imported here.
    """
    if isinstance(exc, (UsageError, FileNotFoundError)):
        return " ".join(str(exc).split())
    if isinstance(exc, (FileExistsError, NotADirectoryError, IsADirectoryError, PermissionError)) and exc.filename:
        return f"{exc.filename}: {exc.strerror or exc}"  # e.g. an --out directory that is a file
    names = (("protocol.f1.capture", "CaptureError"), ("protocol.recording", "RecordingError"))
    bad_input = tuple(c for m, n in names if (c := getattr(sys.modules.get(m), n, None)) is not None)
    if bad_input and isinstance(exc, bad_input):
        return " ".join(str(exc).split())
    validation = getattr(sys.modules.get("pydantic"), "ValidationError", None)
    # an options model built from the flags (TrainConfig, RunOptions, …), not any message a bug built
    if validation is not None and isinstance(exc, validation) and exc.title.endswith(_OPTION_MODELS):
        from protocol.settings import describe_validation_error

        return f"invalid options: {describe_validation_error(exc)}"
    return None


def build_parser(only: str | None = None) -> argparse.ArgumentParser:
    parser = Parser(prog="deepracing", description="Vision-based autonomous racing for the F1 games (AdmiralNet).")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    modules = [only] if only else _available_modules()
    for module in modules:
        importlib.import_module(module).register(sub)
    return parser


def honour_sigint() -> None:
    """Make SIGINT stop this process even if it started with SIGINT ignored.

    A non-interactive shell starts a background job (``deepracing server &`` in a script, a CI
    runner) with SIGINT ignored, and Python then never raises KeyboardInterrupt. The demo stops its
    roles with SIGINT, and so do the tests: such a server printed its status for 30 s after one.
    """
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)


def main(argv: list[str] | None = None) -> int:
    if argv is None:  # the program itself, not a call from Python (which keeps its own handlers)
        honour_sigint()
    argv = sys.argv[1:] if argv is None else argv
    first = next((a for a in argv if not a.startswith("-")), None)
    only = COMMANDS.get(first) if first else None
    if only is not None and importlib.util.find_spec(only) is None:
        only = None
    parser = build_parser(only)
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except KeyboardInterrupt:
        return 130
    except Exception as exc:
        message = user_error(exc)
        if message is None:
            raise
        print(f"deepracing {args.command}: error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
