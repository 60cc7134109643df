"""Stand-in policies for tests: tiny analytic actors exported and loaded through the same path as
trained ones (policies.training.export.export_actor, policies.runtime.PolicyModel), so that tests run real
ONNX models without waiting for training."""

from __future__ import annotations

from pathlib import Path

import torch

from policies.observations import ObservationConfig
from policies.runtime import PolicyModel
from policies.training.export import export_actor


class TrackAhead(torch.nn.Module):
    """A stand-in pi_trt: accelerate towards q(t + 0.2 s), damped by the measured velocity."""

    def forward(self, obs):
        return torch.tanh(-6.0 * obs[:, 3:6] - 2.0 * obs[:, 18:21])


class Sidestep(torch.nn.Module):
    """A stand-in pi_cva: always push east."""

    def forward(self, obs):
        return torch.tanh(obs[:, :3] * 0.0 + torch.tensor([[0.0, 3.0, 0.0]]))


def standin_policies(folder: Path, config: ObservationConfig) -> tuple[PolicyModel, PolicyModel]:
    """(trt, cva) ONNX stand-ins written to folder and loaded with their metadata checked."""
    trt = export_actor(TrackAhead(), folder / "trt.onnx", "trt", config, {"test": "analytic"})
    cva = export_actor(Sidestep(), folder / "cva.onnx", "cva", config, {"test": "analytic"})
    return PolicyModel.load(trt, "trt", config), PolicyModel.load(cva, "cva", config)


class SingleTrackAhead(torch.nn.Module):
    """A stand-in single agent: the trt stand-in on the tracking part of the single observation."""

    def __init__(self, encoding_size: int):
        super().__init__()
        self.offset = encoding_size

    def forward(self, obs):
        o = self.offset
        return torch.tanh(-6.0 * obs[:, o + 3 : o + 6] - 2.0 * obs[:, o + 18 : o + 21])


def standin_single(folder: Path, config: ObservationConfig) -> PolicyModel:
    """A single-agent ONNX stand-in written to folder and loaded with its metadata checked."""
    path = export_actor(SingleTrackAhead(config.encoding.size), folder / "single.onnx", "single", config, {})
    return PolicyModel.load(path, "single", config)
