"""``rfp`` (and ``python -m learner``): the command line. Each sub-command is a thin
layer over a stage's ``main(config) -> path``.

:data:`COMMANDS` maps each sub-command to its module and one line of help; only the
module of the command given is imported. A stage module provides
``add_arguments(parser)`` and either ``config_from_args(args)`` (then its
``main(config) -> Path`` is called) or ``run(args) -> Path``. No module imports
this one.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from common.config import ConfigError
from common.errors import RunStopped

#: Sub-command -> (stage module, one line of help, what its output path is).
COMMANDS: dict[str, tuple[str, str, str]] = {
    "train": (
        "learner.train",
        "train a feature network with REINFORCE through the black box",
        "run directory",
    ),
    "eval": (
        "learner.eval.pose",
        "evaluate feature networks for relative pose with the paper's protocol",
        "output",
    ),
    "viz": (
        "learner.eval.viz",
        "pictures: matches, heat-map and match-probability changes between checkpoints",
        "output",
    ),
    "ngransac-init": (
        "learner.ngransac.init",
        "initialise NG-RANSAC's network on a backbone's correspondences "
        "(KL divergence to the ground-truth target weights)",
        "output",
    ),
    "bench": (
        "learner.bench.bench",
        "benchmark the black box, the rollout actors, the learner and full "
        "training steps against the paper's sequential loop (JSON + markdown "
        "table)",
        "output",
    ),
    "plot": (
        "learner.plot",
        "draw loss, pose-error and throughput curves of a run directory to PNG",
        "output",
    ),
    "eval-homography": (
        "learner.eval.homography",
        "mean matching accuracy on HPatches-style or generated homography sequences",
        "output",
    ),
    "eval-sfm": (
        "learner.eval.sfm",
        "structure from motion (COLMAP) from our key points and matches: Table 2",
        "output",
    ),
    "reconstruct": (
        "learner.reconstruct",
        "a folder of images to a COLMAP model (pycolmap SfM) for --data colmap:DATA",
        "output",
    ),
    "diagnose": (
        "learner.diagnose",
        "gradient SNR; its transfer to held-out pairs; the reward's noise by source; "
        "training vs test key points; reward pull; a run's shift; its objective "
        "on unseen pairs; how far runs moved and whether they agree",
        "output",
    ),
    "calibrate": (
        "learner.calibrate",
        "restore a fine-tuned XFeat's reliability level (the test threshold's count)",
        "output",
    ),
    "headroom": (
        "learner.eval.headroom",
        "how far cleaner matches would move the pose: the AUC when an oracle "
        "removes a share of each pair's false (or true) matches",
        "output",
    ),
    "compare": (
        "learner.eval.compare",
        "paired bootstrap of the AUC difference of two evaluated methods, over "
        "pairs, over images (pairs sharing an image move together) and, with "
        "several networks on a side, over networks",
        "output",
    ),
}


def _chosen(argv: list[str]) -> str | None:
    """The sub-command of ``argv`` (its first word that names one), if any."""
    for word in argv:
        if word in COMMANDS:
            return word
        if not word.startswith("-"):
            return None
    return None


def main(argv: list[str] | None = None):
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(
        prog="rfp",
        description="Reinforced Feature Points: train and evaluate feature networks "
        "for relative pose with REINFORCE through RANSAC / NG-RANSAC.",
    )
    sub = parser.add_subparsers(dest="command", required=True)
    chosen = _chosen(argv)
    module = None
    for command, (name, help_, _) in COMMANDS.items():
        p = sub.add_parser(command, help=help_, description=help_)
        if command == chosen:
            module = importlib.import_module(name)
            module.add_arguments(p)
    args = parser.parse_args(argv)
    assert module is not None  # argparse exits on an unknown or missing command
    try:
        if hasattr(module, "config_from_args"):
            out = module.main(module.config_from_args(args))
        else:
            out = module.run(args)
        print(f"{COMMANDS[args.command][2]}: {out}")
        return out
    except (ConfigError, FileNotFoundError, FileExistsError, ValueError) as e:
        print(f"rfp {args.command}: error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    except RunStopped as e:
        print(f"rfp {args.command}: stopped: {e}", file=sys.stderr)
        raise SystemExit(3) from None


def entry() -> int:
    """The ``rfp`` console script: exit status 0 on success (``main`` returns the
    output path, which ``sys.exit`` would print and turn into status 1)."""
    main()
    return 0
