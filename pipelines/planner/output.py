"""What a planner returns for a batch of scenes: the selected trajectory and every candidate it weighed.

The contract between the planner (`pipelines.planner`) and evaluation (`cddrive eval`, `cddrive ablate`).
Baseline agents (constant velocity, ego-status MLP, human, PDM-Closed, vocabulary oracle) return the same
object; an agent without candidates returns its one trajectory as a single candidate.

Shapes: B scenes, C candidates (2K = 512 for CdDrive's unified set at K = 256), n poses, M predicted
sub-scores. Poses in the current ego rear-axle frame (x forward, y left), metres and radians.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import torch

from ..core.errors import DataFormatError

#: candidate_source values
SOURCE_VOCAB = 0
SOURCE_REFINED = 1
SOURCE_OTHER = 2


@dataclass(frozen=True)
class PlanOutput:
    """Attributes:
        trajectory: (B, n, 3) the selected trajectory of every scene.
        selected: (B,) int64 index of the selected candidate.
        candidates: (B, C, n, 3) every candidate scored.
        candidate_source: (C,) int8: SOURCE_VOCAB, SOURCE_REFINED or SOURCE_OTHER.
        candidate_anchor: (C,) int64 vocabulary index a candidate comes from (-1 when none).
        sub_scores: (B, C, M) float32 predicted sub-scores in [0, 1] (M may be 0).
        metric_names: the M sub-score names (NAVSIM's field names, e.g. "no_at_fault_collisions").
        imitation: (B, C) float32 predicted imitation probability (softmax over C), or None.
        score: (B, C) float32 the decision score the selection maximised.
        interval_s: time between poses (s).
    """

    trajectory: torch.Tensor
    selected: torch.Tensor
    candidates: torch.Tensor
    candidate_source: torch.Tensor
    candidate_anchor: torch.Tensor
    sub_scores: torch.Tensor
    metric_names: tuple[str, ...]
    imitation: torch.Tensor | None
    score: torch.Tensor
    interval_s: float = 0.5


def concat_outputs(outputs: Sequence[PlanOutput]) -> PlanOutput:
    """The outputs of consecutive sub-batches (e.g. one scene each) as one batch, scenes in the order given.

    Args:
        outputs: PlanOutputs of B_1, B_2, ... scenes with one candidate layout (the same C, sources, anchors,
            metric names and interval), on one device.
    Returns:
        PlanOutput of sum(B_i) scenes.
    Raises:
        DataFormatError: outputs of different candidate layouts.
    """
    if not outputs:
        raise DataFormatError("no outputs to concatenate", expected="at least one PlanOutput")
    first = outputs[0]
    for o in outputs[1:]:
        if (o.metric_names != first.metric_names or o.interval_s != first.interval_s
                or not torch.equal(o.candidate_source, first.candidate_source)
                or not torch.equal(o.candidate_anchor, first.candidate_anchor)
                or (o.imitation is None) != (first.imitation is None)):
            raise DataFormatError("plan outputs of different candidate layouts (sources, anchors, metric names, "
                                  "interval or imitation)", expected="sub-batches planned with one configuration")
    cat = lambda name: torch.cat([getattr(o, name) for o in outputs], dim=0)  # noqa: E731
    return PlanOutput(cat("trajectory"), cat("selected"), cat("candidates"), first.candidate_source,
                      first.candidate_anchor, cat("sub_scores"), first.metric_names,
                      None if first.imitation is None else cat("imitation"), cat("score"), first.interval_s)
