"""A policy file at flight time: load it with onnxruntime, check it against the code, run it.

`PolicyModel.load(path, kind, observation_config)` refuses, with a `PolicyLoadError` naming the file and
the field, a missing file, a file that is not a valid ONNX model, and any metadata (policies/training/export.py)
that does not match what this code would feed it: kind, observation layout and version, obs_dim,
act_dim, action scale. There is no fallback. `act(obs)` is then a pure function of obs (one thread, no
clock, no I/O).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import stat
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import onnxruntime as ort

from policies.observations import ACT_DIM, KINDS, ObservationConfig

META_PREFIX = "dualtrack."


class PolicyLoadError(RuntimeError):
    """A policy file that cannot be flown. `path` and `field` say which file and what is wrong in it."""

    def __init__(self, path: str | Path, field: str, message: str):
        self.path = str(path)
        self.field = field
        super().__init__(f"{path}: {field}: {message}")


@dataclass(frozen=True)
class PolicyInfo:
    """What a policy file says about itself (its metadata_props, parsed)."""

    kind: str
    obs_layout: str
    obs_version: str
    obs_dim: int
    act_dim: int
    action_scale_mps: float
    train_config: dict
    git_commit: str
    git_dirty: bool


class PolicyModel:
    """One loaded policy. Use `PolicyModel.load`; `act` maps an observation to an action in [-1, 1]^3."""

    def __init__(self, path: Path, session: ort.InferenceSession, info: PolicyInfo, model_bytes: bytes | None = None):
        self.path = path
        self._session = session
        self.info = info
        # The exact bytes onnxruntime was given (the flight log attaches these, never the file read again).
        self.model_bytes = model_bytes
        self.model_sha256 = None if model_bytes is None else hashlib.sha256(model_bytes).hexdigest()
        self._input = session.get_inputs()[0].name
        self._output = session.get_outputs()[0].name

    @property
    def kind(self) -> str:
        return self.info.kind

    @property
    def obs_dim(self) -> int:
        return self.info.obs_dim

    @classmethod
    def load(cls, path: str | Path, kind: str, observation_config: ObservationConfig) -> PolicyModel:
        """Load and check a policy file for `kind` (trt | cva | single) under `observation_config`."""
        path = Path(path)
        if kind not in KINDS:
            raise PolicyLoadError(path, "kind", f"unknown kind {kind!r}; expected one of {', '.join(KINDS)}")
        model_bytes = _read_model_file(path)
        options = ort.SessionOptions()
        options.intra_op_num_threads = 1
        options.inter_op_num_threads = 1
        options.log_severity_level = 3
        try:
            session = ort.InferenceSession(model_bytes, sess_options=options, providers=["CPUExecutionProvider"])
        except Exception as exc:  # onnxruntime raises its own types for a corrupt model
            raise PolicyLoadError(path, "file", f"not a valid ONNX model ({type(exc).__name__}: {exc})") from exc
        info = _read_info(path, session.get_modelmeta().custom_metadata_map)
        expected = {
            "kind": kind,
            "obs_layout": observation_config.layout_name(kind),
            "obs_version": observation_config.version,
            "obs_dim": observation_config.obs_dim(kind),
            "act_dim": ACT_DIM,
        }
        for field, want in expected.items():
            got = getattr(info, field)
            if got != want:
                raise PolicyLoadError(path, field, f"the file says {got!r}, this code expects {want!r}")
        if not math.isclose(info.action_scale_mps, observation_config.action_scale_mps, rel_tol=1e-9, abs_tol=1e-12):
            raise PolicyLoadError(
                path,
                "action_scale_mps",
                f"the file says {info.action_scale_mps}, this code expects {observation_config.action_scale_mps}",
            )
        inputs, outputs = session.get_inputs(), session.get_outputs()
        if len(inputs) != 1 or list(inputs[0].shape)[-1] != info.obs_dim:
            raise PolicyLoadError(path, "obs_dim", f"the graph's input is {[i.shape for i in inputs]}")
        if len(outputs) != 1 or list(outputs[0].shape)[-1] != info.act_dim:
            raise PolicyLoadError(path, "act_dim", f"the graph's output is {[o.shape for o in outputs]}")
        return cls(path, session, info, model_bytes)

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The action (3,) float32 in [-1, 1] for one observation (obs_dim,) float32.

        Raises ValueError on a wrong shape or a non-finite value: those never reach the network."""
        x = np.asarray(obs, dtype=np.float32)
        if x.shape != (self.info.obs_dim,):
            raise ValueError(f"{self.path.name}: observation must have shape ({self.info.obs_dim},), got {x.shape}")
        if not np.isfinite(x).all():
            raise ValueError(
                f"{self.path.name}: observation has NaN or infinite values at {np.flatnonzero(~np.isfinite(x))}"
            )
        (action,) = self._session.run([self._output], {self._input: x.reshape(1, -1)})
        action = np.asarray(action, dtype=np.float32).reshape(ACT_DIM)
        # In place: the switch's look-ahead calls this w times per step. NaN stays NaN (apply_action refuses it).
        np.maximum(action, -1.0, out=action)
        return np.minimum(action, 1.0, out=action)


MAX_MODEL_BYTES = 256 * 1024 * 1024  # a policy is a few hundred kB; nothing near this is one


def _read_model_file(path: Path) -> bytes:
    """The bytes of a policy file: a regular file of at most MAX_MODEL_BYTES, opened without blocking and
    checked on the open descriptor (a FIFO or a device is refused at once, never waited on or read)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise PolicyLoadError(path, "file", "no such policy file") from None
    except OSError as exc:
        raise PolicyLoadError(path, "file", f"cannot read it: {exc.strerror}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise PolicyLoadError(path, "file", "not a regular file")
        if st.st_size > MAX_MODEL_BYTES:
            raise PolicyLoadError(path, "file", f"{st.st_size:,} bytes; a policy file is at most {MAX_MODEL_BYTES:,}")
        chunks, left = [], st.st_size + 1
        while left > 0:
            chunk = os.read(fd, min(left, 1 << 20))
            if not chunk:
                break
            chunks.append(chunk)
            left -= len(chunk)
    except OSError as exc:
        raise PolicyLoadError(path, "file", f"cannot read it: {exc.strerror}") from None
    finally:
        os.close(fd)
    data = b"".join(chunks)
    if len(data) != st.st_size:
        raise PolicyLoadError(path, "file", "it changed size while it was read")
    return data


def _read_info(path: Path, meta: dict[str, str]) -> PolicyInfo:
    def get(field: str) -> str:
        key = META_PREFIX + field
        if key not in meta:
            raise PolicyLoadError(
                path, field, f"missing metadata {key!r}; was the file written by policies/training/export.py?"
            )
        return meta[key]

    def integer(field: str) -> int:
        try:
            return int(get(field))
        except ValueError as exc:
            raise PolicyLoadError(path, field, f"not an integer: {get(field)!r}") from exc

    # read in the order of META_KEYS, so that the first field that is wrong is the one reported
    kind, obs_layout, obs_version = get("kind"), get("obs_layout"), get("obs_version")
    obs_dim, act_dim = integer("obs_dim"), integer("act_dim")
    try:
        scale = float(get("action_scale_mps"))
    except ValueError as exc:
        raise PolicyLoadError(path, "action_scale_mps", f"not a number: {get('action_scale_mps')!r}") from exc
    try:
        train_config = json.loads(get("train_config"))
    except json.JSONDecodeError as exc:
        raise PolicyLoadError(path, "train_config", f"not JSON ({exc})") from exc
    commit = get("git_commit")
    if not commit:
        raise PolicyLoadError(path, "git_commit", "empty")
    return PolicyInfo(
        kind=kind,
        obs_layout=obs_layout,
        obs_version=obs_version,
        obs_dim=obs_dim,
        act_dim=act_dim,
        action_scale_mps=scale,
        train_config=train_config,
        git_commit=commit,
        git_dirty=meta.get(META_PREFIX + "git_dirty", "false") == "true",
    )
