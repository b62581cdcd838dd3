"""The ``assent`` command.

Each sub-command lives in its own module, imported only when it is run. A command module
defines ``add_arguments(parser)`` and ``run(args) -> int | None`` (``None`` means 0).
"""

from __future__ import annotations

import argparse
import importlib
import sys

#: command words → module implementing it
COMMANDS: dict[tuple[str, ...], tuple[str, str]] = {
    ("serve",): ("server.main", "start the console (FastAPI + viser) on a local port"),
    ("train", "flap"): ("core.training.flap", "train the tissue-flap U-Net (paper 003)"),
    ("eval", "flap"): ("core.training.flap_eval", "evaluate a flap U-Net (IoU, precision, recall)"),
    ("train", "thread"): ("core.training.thread", "train the suture-thread U-Net (paper 002)"),
    ("eval", "thread"): ("core.training.thread_eval", "evaluate a thread U-Net (IoU, Dice, recall)"),
    ("thread3d",): ("core.tools.thread3d", "3D suture thread and grasp pose from a stereo pair"),
    ("bench", "retraction"): ("core.bench.retraction", "visible-background gain of scripted retractions"),
    ("bench", "latency"): ("core.bench.latency", "StereoFrame → retraction plan latency"),
    ("bench", "stop"): ("core.bench.stop", "hold-to-run stops within one control period"),
    ("bench", "needle-planner"): ("core.bench.needle_planner", "needle path optimiser vs brute force"),
    ("bench", "needle-pose"): ("core.bench.needle_pose", "marker-based needle pose RMSE"),
    ("bench", "thread"): ("core.bench.thread", "thread segmentation, 3D length error, latency"),
    ("bench", "grasp"): ("core.bench.grasp", "whole thread grasps in simulation (paper 002 Table IV)"),
    ("bench", "suture"): ("core.bench.suture", "whole suturing gestures on the Raven pair (paper 001 Tables III–V)"),
    ("bench", "review"): ("server.bench_review", "session review reads at scale, SQLite and PostgreSQL"),
    ("bench", "page"): ("server.bench_page", "the console page in chromium: holds cut, keyup → halt, live rates"),
}


def _usage() -> str:
    lines = ["usage: assent COMMAND [options]", "", "commands:"]
    for words, (_, help_) in COMMANDS.items():
        lines.append(f"  {' '.join(words):<22} {help_}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    for n in (2, 1):
        words = tuple(argv[:n])
        if words in COMMANDS:
            module_name, help_ = COMMANDS[words]
            parser = argparse.ArgumentParser(prog="assent " + " ".join(words), description=help_)
            module = importlib.import_module(module_name)
            module.add_arguments(parser)
            args = parser.parse_args(argv[n:])
            return int(module.run(args) or 0)
    known = sorted({w[0] for w in COMMANDS})
    if argv and argv[0] not in ("-h", "--help"):
        print(f"assent: unknown command {' '.join(argv[:2])!r}; known: {', '.join(known)}", file=sys.stderr)
        print(_usage(), file=sys.stderr)
        return 2
    print(_usage())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
