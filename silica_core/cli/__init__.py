"""The ``silica`` command. Each subcommand lives in its own module with ``configure(parser)`` and
``run(args) -> int``; modules are imported only when their command runs (startup stays fast)."""

from __future__ import annotations

import argparse
import importlib
import importlib.util  # not imported by `import importlib` alone (a plain `pip install .` crashed)
import logging
import sys

#: name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "predict": ("silica_core.cli.predict", "predict glass mask and depth for image files"),
    "serve": ("app.cli", "run the HTTP + WebSocket inference service"),
    "synth": ("silica_core.cli.synth", "render a synthetic glass-scene dataset"),
    "train": ("silica_core.cli.train", "train a SILICA checkpoint with the paper's joint loss"),
    "eval": ("silica_core.cli.eval", "evaluate a checkpoint on a folder dataset (paper protocol)"),
    "build-model": ("silica_core.cli.build", "write a randomly initialised checkpoint (tiny or sd2 configs)"),
    "inspect": ("silica_core.cli.inspect", "show the profile a checkpoint would be run with, and its weights"),
    "export": ("silica_core.cli.export", "write a checkpoint trained here in the paper authors' release layout"),
    "bag": ("silica_core.cli.bag", "glass mask, repaired depth and points for a ROS bag's RGB-D frames (MCAP out)"),
}


def _available() -> dict[str, tuple[str, str]]:
    out = {}
    for name, (mod, text) in COMMANDS.items():
        if importlib.util.find_spec(mod.rsplit(".", 1)[0]) is None:
            continue
        try:
            if importlib.util.find_spec(mod) is None:
                continue
        except ModuleNotFoundError:
            continue
        out[name] = (mod, text)
    return out


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    commands = _available()
    parser = argparse.ArgumentParser(prog="silica", description="SILICA: glass segmentation and glass-aware depth")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (_, text) in commands.items():
        sub.add_parser(name, help=text, add_help=False)
    # parse the command name first, then let its module define the rest
    known, rest = parser.parse_known_args(argv)
    if not known.command:
        parser.print_help()
        return 2
    module = importlib.import_module(commands[known.command][0])
    cmd_parser = argparse.ArgumentParser(prog=f"silica {known.command}", description=commands[known.command][1])
    module.configure(cmd_parser)
    args = cmd_parser.parse_args(rest)
    logging.basicConfig(level=logging.DEBUG if known.verbose else logging.INFO,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from silica_protocol.errors import SilicaError

    try:
        return int(module.run(args) or 0)
    except SilicaError as exc:
        print(f"silica {known.command}: error [{exc.code}]: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
