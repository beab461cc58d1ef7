"""A policy trained with LeRobot's own scripts, run on the scanning task (the Gymnasium env).

LeRobot's policies need LeRobot and the torch and torchvision it pins, which clash with this
project's (tests/lerobot/build-venv.sh builds its own venv). So the policy runs in a process of
that venv: this file, run there as a script, imports only numpy, torch and lerobot (nothing of
gammapilot), loads the checkpoint with its own pre- and post-processors (LeRobot's
normalisation) and answers one action per observation through LeRobot's `select_action` (its
action queue or temporal ensembling, as `lerobot-eval` runs it). `LeRobotPolicy` starts it and
talks to it over its stdin and stdout:

  request:  one JSON line {"op": "reset" | "act" | "close"}; after "act" the observation's
            arrays rgb uint8 [H, W, 3], mask uint8 [H, W] (0/1), depth float32 [H, W] m and
            pose float32 [7], each in NumPy's .npy format (read with allow_pickle=False),
            after its length in bytes (8 bytes, little-endian)
  reply:    one JSON line {"ok": true} or {"ok": false, "error": "..."}; after "act" the action
            as float32 [D] in .npy; the first line, before any request, describes the policy
            ({"ok": true, "type", "inputs", "action_dim", "action_names"})

The env's observation goes to the policy's features as `gammapilot dataset export` named them:
rgb -> observation.images.rgb (float [0, 1], channels first), mask ->
observation.images.mask, depth -> observation.depth, pose -> observation.state. Its action is
the export's `--action`: the N-step delta or the per-tick delta (the env's `action="delta"` or
`"step"`), with "+done" an eighth component, the stop probability (the env's done).

    policy = LeRobotPolicy("runs/act/checkpoints/last/pretrained_model")
    env = gymnasium.make("gammapilot/ProbeScan-v0", action=policy.env_action)
    obs, _ = env.reset(seed=0); policy.reset()
    obs, reward, terminated, truncated, info = env.step(policy.act(obs))
"""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import tempfile
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np

try:  # in this project's venv; the child in LeRobot's venv needs none of it
    from gammapilot.sim_harness.dataset_cli import ACTION_LAYOUTS
except ImportError:
    ACTION_LAYOUTS = ()

OBS_KEYS = ("rgb", "mask", "depth", "pose")
FEATURE_OF = {"observation.images.rgb": "rgb", "observation.images.mask": "mask",
              "observation.depth": "depth", "observation.state": "pose"}
DEFAULT_PYTHON = ".venv-lerobot/bin/python"  # the venv tests/lerobot/build-venv.sh builds
# the env's action kind of each export layout: the N-step delta, or the per-tick step
ENV_ACTION = {k: "delta" if k.startswith("delta") else "step" for k in ACTION_LAYOUTS}

__all__ = ["ENV_ACTION", "LeRobotPolicy", "LeRobotPolicyError", "export_action_layout"]


class LeRobotPolicyError(RuntimeError):
    """The LeRobot policy's process failed, or the checkpoint does not fit the task."""


def _write_array(out: IO[bytes], x: np.ndarray) -> None:
    """One array: its .npy bytes' length (8 bytes, little-endian), then the bytes."""
    buf = io.BytesIO()  # .npy through memory: NumPy's file path asks a pipe for its position
    np.lib.format.write_array(buf, np.ascontiguousarray(x), allow_pickle=False)
    out.write(len(buf.getvalue()).to_bytes(8, "little") + buf.getvalue())


def _read_array(inp: IO[bytes]) -> np.ndarray:
    n = int.from_bytes(_read_exactly(inp, 8), "little")
    return np.lib.format.read_array(io.BytesIO(_read_exactly(inp, n)), allow_pickle=False)


def _read_exactly(inp: IO[bytes], n: int) -> bytes:
    data = inp.read(n)
    if len(data) != n:
        raise EOFError(f"the stream ended {n - len(data)} bytes short")
    return data


def export_action_layout(pretrained: str | Path) -> str | None:
    """Return the `--action` of the export a checkpoint was trained on, where it can be read.

    From the checkpoint's train_config.json (LeRobot writes it beside the weights): its
    dataset root's meta/gammapilot.json (the export's sidecar). None where either is missing.
    """
    cfg = Path(pretrained) / "train_config.json"
    try:
        root = json.loads(cfg.read_text())["dataset"]["root"]
        side = json.loads((Path(root) / "meta" / "gammapilot.json").read_text())
    except (OSError, KeyError, TypeError, ValueError):
        return None
    layout = side.get("action", "delta")
    return layout if layout in ENV_ACTION else None


class LeRobotPolicy:
    """A LeRobot checkpoint as the scan's policy, in a process of LeRobot's venv.

    Args:
        pretrained: The checkpoint folder (lerobot_train's `checkpoints/NNN/pretrained_model`:
            config.json, model.safetensors and the processors' files).
        python: The LeRobot venv's interpreter.
        action: The export's `--action` layout the policy was trained on ("delta", "tick",
            "delta+done", "tick+done"); None reads it from the checkpoint's training config.
        device: torch's device for the policy ("cpu", "cuda").
        overrides: The policy config's fields to set at inference, e.g. ACT's temporal
            ensembling, {"n_action_steps": 1, "temporal_ensemble_coeff": 0.01}.
    """

    def __init__(self, pretrained: str | Path, python: str | Path = DEFAULT_PYTHON,
                 action: str | None = None, device: str = "cpu",
                 overrides: Mapping[str, Any] | None = None):
        pretrained = Path(pretrained)
        if not (pretrained / "config.json").is_file():
            raise LeRobotPolicyError(f"{pretrained}: not a LeRobot checkpoint (no config.json); "
                                     "give lerobot_train's checkpoints/NNN/pretrained_model")
        if not Path(python).is_file():
            raise LeRobotPolicyError(f"{python}: no such interpreter; build LeRobot's venv with "
                                     "`bash tests/lerobot/build-venv.sh .venv-lerobot`")
        layout = action or export_action_layout(pretrained)
        if layout not in ENV_ACTION:
            raise LeRobotPolicyError(
                f"{pretrained}: the action layout is {layout!r}; give one of "
                f"{', '.join(ENV_ACTION)} (the export's --action the policy was trained on)")
        self.layout = layout
        self.env_action = ENV_ACTION[layout]
        # the child's log (LeRobot's logging) goes to a file, read back into a failure's message
        self._log = tempfile.TemporaryFile()  # noqa: SIM115 (closed by close())
        # offline (weights are local files), and no PYTHONPATH: this venv's packages before
        # LeRobot's would break its imports
        env = {**os.environ, "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1"}
        env.pop("PYTHONPATH", None)
        self._proc = subprocess.Popen(
            [str(python), str(Path(__file__).resolve()), str(pretrained), device,
             json.dumps(dict(overrides or {}))],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._log, env=env)
        try:
            self.info = self._reply("start")
            dim = int(self.info["action_dim"])
            want = 8 if layout.endswith("+done") else 7
            if dim != want:
                raise LeRobotPolicyError(f"{pretrained}: the policy's action has {dim} "
                                         f"components; the layout {layout!r} has {want}")
        except BaseException:
            self.close()
            raise

    def reset(self) -> None:
        """Start a new episode: the policy's action queue (or ensemble) emptied."""
        self._send({"op": "reset"})
        self._reply("reset")

    def act(self, obs: Mapping[str, np.ndarray]) -> dict[str, np.ndarray]:
        """Return the env's action for its observation (delta float32 [7], done float32)."""
        self._send({"op": "act"}, [np.asarray(obs[k]) for k in OBS_KEYS])
        self._reply("act")
        a = _read_array(self._proc.stdout).astype(np.float32).reshape(-1)
        done = float(np.clip(a[7], 0.0, 1.0)) if len(a) == 8 else 0.0
        return {"delta": a[:7], "done": np.array(done, np.float32)}

    def close(self) -> None:
        """End the policy's process."""
        proc = self._proc
        if proc.poll() is None:
            try:
                self._send({"op": "close"})
                proc.wait(timeout=30)
            except (OSError, LeRobotPolicyError, subprocess.TimeoutExpired):
                proc.kill()
                proc.wait()
        self._log.close()

    def __enter__(self) -> LeRobotPolicy:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # --- inside -----------------------------------------------------------------------------

    def _send(self, head: Mapping[str, Any], arrays: list[np.ndarray] = ()) -> None:
        try:
            self._proc.stdin.write((json.dumps(head) + "\n").encode())
            for x in arrays:
                _write_array(self._proc.stdin, x)
            self._proc.stdin.flush()
        except (BrokenPipeError, ValueError):
            raise LeRobotPolicyError(f"the LeRobot policy's process ended: {self._tail()}") \
                from None

    def _reply(self, what: str) -> dict[str, Any]:
        line = self._proc.stdout.readline()
        if not line:
            self._proc.wait()
            raise LeRobotPolicyError(f"the LeRobot policy's process ended at {what} (exit "
                                     f"{self._proc.returncode}): {self._tail()}")
        msg = json.loads(line)
        if not msg.get("ok"):
            raise LeRobotPolicyError(f"the LeRobot policy failed at {what}: {msg.get('error')}")
        return msg

    def _tail(self, n: int = 2000) -> str:
        self._log.seek(0)
        return self._log.read().decode(errors="replace")[-n:].strip() or "(no output)"


# ---------------------------------------------------------------------------------------------
# the child: run in LeRobot's venv as `python lerobot_policy.py PRETRAINED DEVICE`


def _serve(pretrained: str, device: str, overrides: Mapping[str, Any]) -> None:
    # the protocol owns the real stdout; whatever the libraries print goes to stderr
    out = os.fdopen(os.dup(1), "wb")
    os.dup2(2, 1)
    inp = sys.stdin.buffer

    def reply(msg: Mapping[str, Any], array: np.ndarray | None = None) -> None:
        out.write((json.dumps(msg) + "\n").encode())
        if array is not None:
            _write_array(out, array)
        out.flush()

    import torch
    from lerobot.configs.policies import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class, make_pre_post_processors

    try:
        cfg = PreTrainedConfig.from_pretrained(pretrained)
        cfg.device = device
        for key, value in overrides.items():
            if not hasattr(cfg, key):
                raise ValueError(f"the {cfg.type} config has no field {key!r}")
            setattr(cfg, key, value)
        cfg.__post_init__()  # the config's own checks of the fields set
        policy = get_policy_class(cfg.type).from_pretrained(pretrained, config=cfg)
        policy.eval()
        pre, post = make_pre_post_processors(
            cfg, pretrained_path=pretrained,
            preprocessor_overrides={"device_processor": {"device": device}})
        # the features the env gives; LeRobot's policies read the state and the images of the
        # input features (the export's other observation.* arrays are not the model's inputs)
        inputs = [k for k in cfg.input_features if k in FEATURE_OF]
        unknown = [k for k in cfg.image_features if k not in FEATURE_OF]
        if unknown or "observation.state" not in inputs:
            raise ValueError(f"the policy takes {', '.join(unknown or ['no observation.state'])}"
                             f"; the env gives {', '.join(FEATURE_OF)}")
        action_ft = cfg.output_features["action"]  # what select_action gives
    except Exception as e:  # reported to the parent, which raises
        reply({"ok": False, "error": f"{type(e).__name__}: {e}"})
        return
    reply({"ok": True, "type": cfg.type, "inputs": inputs, "overrides": dict(overrides),
           "action_dim": int(action_ft.shape[0])})

    def tensor(name: str, x: np.ndarray) -> torch.Tensor:
        if name == "rgb":  # LeRobot's image convention: float [0, 1], channels first
            return torch.from_numpy(x).permute(2, 0, 1).float() / 255.0
        if name in ("mask", "depth"):
            return torch.from_numpy(x.astype(np.float32))[None]
        return torch.from_numpy(x.astype(np.float32))

    while True:
        line = inp.readline()
        if not line:
            return
        op = json.loads(line).get("op")
        if op == "close":
            reply({"ok": True})
            return
        if op == "reset":
            policy.reset()
            reply({"ok": True})
            continue
        if op != "act":
            reply({"ok": False, "error": f"unknown op {op!r}"})
            continue
        arrays = dict(zip(OBS_KEYS, (_read_array(inp) for _ in OBS_KEYS), strict=True))
        try:
            batch = {k: tensor(FEATURE_OF[k], arrays[FEATURE_OF[k]]) for k in inputs}
            with torch.no_grad():
                action = post(policy.select_action(pre(batch)))
            reply({"ok": True}, action.reshape(-1).cpu().numpy().astype(np.float32))
        except Exception as e:  # reported: the parent raises
            reply({"ok": False, "error": f"{type(e).__name__}: {e}"})


if __name__ == "__main__":
    if len(sys.argv) != 4:
        sys.exit("usage: python lerobot_policy.py PRETRAINED DEVICE OVERRIDES_JSON (run by "
                 "LeRobotPolicy)")
    _serve(sys.argv[1], sys.argv[2], json.loads(sys.argv[3]))
