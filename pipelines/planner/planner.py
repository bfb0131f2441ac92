"""`Planner`: a trained checkpoint as an object that plans (what `cddrive eval` uses).

    planner = Planner.load("runs/synth_small/last.pt")          # or the run directory
    out = planner.plan(batch.inputs)                             # PlanOutput (pipelines/planner/output.py)

CdDrive: every candidate of the set (vocab, refined or unified; `candidate_set=` overrides the trained one
for inference-time ablations, `anchors=` plans with a subset of the vocabulary) is scored and the argmax of
the decision score S is selected. The ego-status MLP returns its one trajectory as a single candidate (no
sub-scores), and so does TransFuser (its regressed trajectory).

What eval checks before planning (from the checkpoint): `benchmark` (the targets' version the sim heads
learned), `vocab_sha256` (the hash `cache-metrics` / `cache-features` record), `preset`, `kind`
("cddrive" | "ego-status-mlp" | "transfuser"), `uses_camera`, `num_anchors` (K).

The diffusion noise of a scene is seeded by a digest of the planner inputs it is planned from
(`input_seeds`), which `cddrive eval` (the feature store) and the NAVSIM adapter (NAVSIM's AgentInput) build
bit for bit alike, so both draw the same noise without the scene token NAVSIM does not hand an agent.
"""
from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import torch

from ..core.config import layer_config
from ..core.errors import DataFormatError
from ..features.batch import PlannerInputs
from .checkpoint import load_checkpoint
from .config import PlannerConfig
from .model import CdDrive, ModelOutput, TransfuserOutput, build_model
from .output import SOURCE_OTHER, PlanOutput
from .scorer import decision_score

#: Planner.kind of each model kind (the agent names of `cddrive eval`)
AGENT_KINDS = {"cddrive": "cddrive", "ego_status_mlp": "ego-status-mlp", "transfuser": "transfuser"}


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


#: the scheme of `input_seeds`, recorded in eval manifests (a new scheme gets a new name)
NOISE_SEED_SCHEME = "blake2b-63 of the planner inputs (status, lidar[, camera]), v1"


def input_seeds(inputs: PlannerInputs, camera: bool) -> torch.Tensor:
    """(B,) int64 noise seeds of scenes from exactly the planner inputs the network reads.

    Seed of scene b: one `hashlib.blake2b(digest_size=8, person=b"cddrive-noise")` fed, in this order, for
    status (8,), lidar (1, 256, 256) and, when `camera`, camera (3, 256, 1024): the name in ASCII, the row's
    shape as little-endian int64, then its values as C-ordered little-endian float32 bytes; the 8-byte digest
    read big-endian and shifted right by one bit (a 63-bit int, so it fits int64). Any bit of any input the
    planner reads changes the seed; nothing else (token, batch, device, the other scenes) enters it.

    Args:
        inputs: B scenes' planner inputs (float32, any device).
        camera: include the camera input (the planner reads it: `Planner.uses_camera`).
    Raises:
        DataFormatError: `camera` without a camera input.
    """
    if camera and inputs.camera is None:
        raise DataFormatError("noise seeds of a camera planner from inputs without a camera",
                              expected="PlannerInputs with camera (B, 3, 256, 1024)")
    parts = [("status", inputs.status), ("lidar", inputs.lidar)] + ([("camera", inputs.camera)] if camera else [])
    arrays = [(name.encode("ascii"), np.ascontiguousarray(t.detach().cpu().numpy(), dtype="<f4"))
              for name, t in parts]
    seeds = []
    for b in range(inputs.batch_size):
        h = hashlib.blake2b(digest_size=8, person=b"cddrive-noise")
        for name, array in arrays:
            h.update(name)
            h.update(np.asarray(array.shape[1:], dtype="<i8").tobytes())
            h.update(array[b].tobytes())
        seeds.append(int.from_bytes(h.digest(), "big") >> 1)
    return torch.tensor(seeds, dtype=torch.int64)


class Planner:
    """A trained model in eval mode on one device.

    Attributes:
        benchmark: "v1" | "v2" (None for a model built without a checkpoint); vocab_sha256: 16 hex digits;
        preset: the preset the run started from; kind: "cddrive" | "ego-status-mlp".
    """

    def __init__(self, model: torch.nn.Module, cfg: PlannerConfig, checkpoint: dict | None = None,
                 device: torch.device | str = "cpu"):
        self.model = model.to(device).eval()
        self.cfg = cfg
        self.device = torch.device(device)
        checkpoint = checkpoint or {}
        self.checkpoint_info = {k: v for k, v in checkpoint.items() if k in ("path", "position", "config_hash", "data")}
        data = checkpoint.get("data", {})
        self.benchmark: str | None = data.get("benchmark")
        self.vocab_sha256: str | None = data.get("vocabulary")
        self.preset: str = str(checkpoint.get("config", {}).get("preset", ""))
        self.kind: str = AGENT_KINDS[cfg.kind]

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

    def to(self, device: torch.device | str) -> "Planner":
        self.model.to(device)
        self.device = torch.device(device)
        return self

    @property
    def metric_names(self) -> tuple[str, ...]:
        return self.cfg.metric_names if self.kind == "cddrive" else ()

    @property
    def uses_camera(self) -> bool:
        return self.kind in ("cddrive", "transfuser") and self.cfg.use_camera

    @property
    def num_anchors(self) -> int:
        """K, the vocabulary entries a CdDrive planner refines (0 for the ego-status MLP)."""
        return self.cfg.vocab_size if self.kind == "cddrive" else 0

    @torch.no_grad()
    def plan(self, inputs: PlannerInputs, candidate_set: str | None = None, decision: str | None = None,
             anchors: torch.Tensor | None = None, seeds: torch.Tensor | None = None) -> PlanOutput:
        """Plan a batch in one forward: inputs (B, ...) -> PlanOutput with the selected (B, n, 3) and every
        candidate.

        The diffusion noise of scene i is drawn from a generator seeded with seeds[i] (default
        `input_seeds(inputs, self.uses_camera)`), so it does not depend on the batch. The network's numbers do,
        at float rounding (CPU and GPU kernels choose their algorithm and blocking by the batch size; measured
        in docs/cli.md), which the scorer's argmax can turn into another selected candidate on a near-tie:
        `pipelines.evaluate.agents.PlannerAgent` therefore runs one scene per forward unless told otherwise.

        Args:
            candidate_set: vocab | refined | unified (None: the trained one).
            decision: the decision rule (None: the trained one).
            anchors: (K',) vocabulary indices to plan with (None: all K).
            seeds: (B,) int64 per-scene noise seeds (None: `input_seeds` of the inputs).
        """
        if isinstance(self.model, CdDrive):
            if seeds is None:
                seeds = input_seeds(inputs, self.uses_camera)
            inputs = inputs.to(self.device)
            out = self.model(inputs, candidate_set=candidate_set, anchors=anchors, noise_seeds=seeds)
            return select(out, self.cfg, decision)
        inputs = inputs.to(self.device)
        traj = self.model(inputs)
        traj = (traj.trajectory if isinstance(traj, TransfuserOutput) else traj).float()
        b = traj.shape[0]
        z = torch.zeros(b, 1, device=traj.device)
        return PlanOutput(traj, torch.zeros(b, dtype=torch.long, device=traj.device), traj[:, None],
                          torch.tensor([SOURCE_OTHER], dtype=torch.int8), torch.tensor([-1]),
                          torch.zeros(b, 1, 0, device=traj.device), (), None, z, self.cfg.interval_s)
