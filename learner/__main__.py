"""``python -m learner CMD ...`` is ``rfp CMD ...``."""

from learner.cli import entry

raise SystemExit(entry())
