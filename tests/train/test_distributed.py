"""Two CPU processes with gloo (torchrun's environment) end with identical weights."""
from __future__ import annotations

import os
import socket
from pathlib import Path

import pytest
import torch
import torch.multiprocessing as mp


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _weights_worker(rank: int, world: int, port: int, out: str) -> None:
    """Train, then save this process's own parameters."""
    import pipelines.train.loop as loop
    captured = {}
    real = loop.build_model

    def capture(*a, **k):
        m = real(*a, **k)
        captured["model"] = m
        return m
    loop.build_model = capture
    os.environ.update({"RANK": str(rank), "WORLD_SIZE": str(world), "LOCAL_RANK": str(rank),
                       "MASTER_ADDR": "127.0.0.1", "MASTER_PORT": str(port)})
    torch.set_num_threads(1)
    import torch.distributed as dist

    from pipelines.train.config import resolve_train_config
    from pipelines.train.presets import preset
    from pipelines.train.toy import tiny_train_overrides, toy_data
    cfg = resolve_train_config(preset("synth-small"), tiny_train_overrides(epochs=1, batch_size=8, plot_every_epochs=-1,
                                                                           device="cpu"))
    data = toy_data(16, 12, 16)                                  # 12 validation scenes: 2 batches, one per rank
    res = loop.train(cfg, data, Path(out) / "run")
    alone = loop.validate(captured["model"], data, cfg, torch.device("cpu")) if rank == 0 else {}
    torch.save({"steps": res.steps, "state": captured["model"].state_dict(), "val": res.last_validation,
                "val_alone": alone}, Path(out) / f"rank{rank}.pt")
    dist.barrier()
    dist.destroy_process_group()


def test_two_process_gloo_ddp_ends_with_identical_weights(tmp_path):
    mp.start_processes(_weights_worker, args=(2, _free_port(), str(tmp_path)), nprocs=2, join=True,
                       start_method="spawn")
    a, b = (torch.load(tmp_path / f"rank{r}.pt", weights_only=False) for r in (0, 1))
    assert a["steps"] == b["steps"] == 2                         # 16 scenes / global batch 8
    init = torch.load(tmp_path / "run" / "last.pt", weights_only=False)
    assert init["position"]["step"] == 2 and len(init["rng"]) == 2
    # the processes' validation shares merged equal one process validating every scene with the same weights
    assert a["val"]["val_scenes"] == 12 and b["val"] == {}
    assert a["val"].keys() == a["val_alone"].keys()
    for key, value in a["val_alone"].items():
        assert a["val"][key] == (None if value is None else pytest.approx(value, rel=1e-9)), key
    for k in a["state"]:
        assert torch.equal(a["state"][k], b["state"][k]), k
        assert torch.equal(a["state"][k], init["state"]["model"][k]), k
