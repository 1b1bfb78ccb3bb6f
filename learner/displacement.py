"""Did runs move the weights the same way? Each network's displacement from a
reference (the pretrained one), per parameter tensor and over all of them:
its norm, its norm relative to the reference tensor's, and the cosine between
every two networks' displacements.

Why in weight space: a held-out AUC moves by a point or two between networks
whose updates are nearly equal, because RANSAC's outcome on a pair is a chaotic
function of the key points, so two seeds of a run can read +2.0 and +0.7 while
training moved them nearly the same way (issue 15's K8 and K8s1: cosines 0.98-0.999 on
every tensor of the key-point head, and 0.75-0.99 with a run at a quarter of the
rate and half the steps). A shuffled-loss control's displacement is what noise
does in the same number of steps: if the reward drives a run, two seeds agree
with each other (cosine near 1), not with the control, and they move further
than it. An isotropic random direction in ``n`` dimensions has cosine about
``1 / sqrt(n)`` with any fixed one (the table's last row), but SGD noise is not
isotropic: two shuffled-loss controls (issue 15's K7c and K8c) share a cosine of
-0.17 where ``1 / sqrt(n)`` is 0.008, so read a run's agreement against its
controls', not against that scale.

Only floating-point tensors that some network moved are reported (integer
buffers, e.g. batch-norm counters, and frozen tensors are left out).
"""

from __future__ import annotations

import itertools
import math

import torch

ALL = "all"


def _flat(state: dict[str, torch.Tensor], keys: list[str]) -> torch.Tensor:
    return torch.cat([state[k].detach().double().flatten() for k in keys])


def displacements(
    reference: dict[str, torch.Tensor], states: dict[str, dict[str, torch.Tensor]]
) -> dict[str, dict]:
    """Per moved tensor (and ``all``, their concatenation): ``size``,
    ``reference_norm``, per network ``norm`` and ``relative`` (norm over the
    reference's) and per two networks ``cosine`` (keyed ``"a|b"``; None where
    either did not move). ``states`` are state dicts with the reference's keys."""
    for name, state in states.items():
        missing = [k for k in reference if k not in state]
        if missing:
            raise ValueError(
                f"{name}: no tensor {missing[0]!r} of the reference "
                f"({len(missing)} missing): not weights of the same network"
            )
    moved = [
        k
        for k, v in reference.items()
        if v.is_floating_point()
        and any(not torch.equal(s[k].to(v.dtype), v) for s in states.values())
    ]
    out = {}
    for key in [*moved, ALL] if moved else []:
        keys = moved if key == ALL else [key]
        ref = _flat(reference, keys)
        deltas = {n: _flat(s, keys) - ref for n, s in states.items()}
        norms = {n: float(d.norm()) for n, d in deltas.items()}
        ref_norm = float(ref.norm())
        cosines = {}
        for a, b in itertools.combinations(deltas, 2):
            den = norms[a] * norms[b]
            cosines[f"{a}|{b}"] = (
                float(deltas[a] @ deltas[b]) / den if den > 0 else None
            )
        out[key] = {
            "size": int(ref.numel()),
            "reference_norm": ref_norm,
            "norm": norms,
            "relative": {
                n: v / ref_norm if ref_norm > 0 else None for n, v in norms.items()
            },
            "cosine": cosines,
        }
    return out


def displacement_table(result: dict[str, dict]) -> str:
    """Markdown: per tensor each network's displacement relative to the
    reference tensor; then per two networks their cosine on every tensor, beside
    ``1 / sqrt(size)``, a random direction's scale."""
    if not result:
        return "No network moved any tensor of the reference."
    keys = list(result)
    names = list(result[ALL]["norm"])
    lines = [
        "**|displacement| / |reference|**",
        "",
        "| tensor | size | " + " | ".join(names) + " |",
        "|---" * (len(names) + 2) + "|",
    ]
    for key in keys:
        r = result[key]
        rel = [f"{v:.2e}" if v is not None else "-" for v in r["relative"].values()]
        lines.append(f"| {key} | {r['size']} | " + " | ".join(rel) + " |")
    if len(names) < 2:
        return "\n".join(lines)
    lines += [
        "",
        "**cosine between displacements** (- where one did not move)",
        "",
        "| networks | " + " | ".join(keys) + " |",
        "|---" * (len(keys) + 1) + "|",
    ]
    for pair in result[ALL]["cosine"]:
        cos = [result[k]["cosine"][pair] for k in keys]
        cells = [f"{v:+.3f}" if v is not None else "-" for v in cos]
        lines.append(f"| {pair.replace('|', ' vs ')} | " + " | ".join(cells) + " |")
    scale = [f"{1 / math.sqrt(result[k]['size']):.3f}" for k in keys]
    lines.append("| 1 / sqrt(size) | " + " | ".join(scale) + " |")
    return "\n".join(lines)
