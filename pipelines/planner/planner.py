"""`Planner`: a trained checkpoint as an object that plans (what `cddrive eval` uses).

    planner = Planner.load("runs/synth_small/last.pt")          # or the run directory
    out = planner.plan(batch.inputs)                             # PlanOutput (pipelines/planner/output.py)

CdDrive: every candidate of the set (vocab, refined or unified; `candidate_set=` overrides the trained one
for inference-time ablations) is scored and the argmax of the decision score S is selected. The ego-status
MLP returns its one trajectory as a single candidate (no sub-scores).
"""
from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import torch

from ..core.config import layer_config
from ..features.batch import PlannerInputs
from .checkpoint import load_checkpoint
from .config import PlannerConfig
from .model import CdDrive, ModelOutput, build_model
from .output import SOURCE_OTHER, PlanOutput
from .scorer import decision_score


def select(out: ModelOutput, cfg: PlannerConfig, decision: str | None = None) -> PlanOutput:
    """The decision over a test forward's candidates -> PlanOutput."""
    probs = torch.sigmoid(out.sim_logits.float())
    score = decision_score(out.imitation_logits, probs, cfg.metric_names, cfg.weights, cfg.w_imitation,
                           decision or cfg.decision)
    sel = score.argmax(1)
    rows = torch.arange(score.shape[0], device=score.device)
    anchor = out.anchor[0] if out.anchor.dim() == 2 else out.anchor
    return PlanOutput(out.candidates[rows, sel], sel, out.candidates, out.source, anchor, probs, cfg.metric_names,
                      out.imitation_logits.float().softmax(-1), score, cfg.interval_s)


class Planner:
    """A trained model in eval mode on one device."""

    def __init__(self, model: torch.nn.Module, cfg: PlannerConfig, checkpoint: dict | None = None,
                 device: torch.device | str = "cpu"):
        self.model = model.to(device).eval()
        self.cfg = cfg
        self.device = torch.device(device)
        self.checkpoint_info = {k: v for k, v in (checkpoint or {}).items()
                                if k in ("path", "position", "config_hash", "data")}

    @classmethod
    def load(cls, checkpoint: str | Path, device: torch.device | str = "cpu") -> "Planner":
        """Build the network a `cddrive train` checkpoint describes and load its weights.

        Raises:
            MissingDataError / DataFormatError: no such file, or a corrupt / foreign file.
        """
        ckpt = load_checkpoint(checkpoint)
        cfg = layer_config(PlannerConfig, ckpt["config"]["model"])
        vocab = ckpt["state"]["model"].get("vocabulary")
        model = build_model(cfg, vocab)
        model.load_state_dict(ckpt["state"]["model"])
        return cls(model, cfg, ckpt, device)

    @property
    def metric_names(self) -> tuple[str, ...]:
        return self.cfg.metric_names

    @torch.no_grad()
    def plan(self, inputs: PlannerInputs, candidate_set: str | None = None, decision: str | None = None) -> PlanOutput:
        """Plan a batch: inputs (B, ...) -> PlanOutput with the selected (B, n, 3) and every candidate."""
        inputs = inputs.to(self.device)
        if isinstance(self.model, CdDrive):
            return select(self.model(inputs, candidate_set=candidate_set), self.cfg, decision)
        traj = self.model(inputs).float()
        b = traj.shape[0]
        z = torch.zeros(b, 1, device=traj.device)
        return PlanOutput(traj, torch.zeros(b, dtype=torch.long, device=traj.device), traj[:, None],
                          torch.tensor([SOURCE_OTHER], dtype=torch.int8), torch.tensor([-1]),
                          torch.zeros(b, 1, 0, device=traj.device), (), None, z, self.cfg.interval_s)
