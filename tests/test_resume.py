"""Runs that survive interruption: the agent loops checkpoint everything and a SIGKILLed run,
started again with the same command, ends with the curve of an uninterrupted one."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torch import nn

from tdm_mbrl.controllers.mbpo import SACAgent, SACSettings
from tdm_mbrl.controllers.optim import MPPISettings
from tdm_mbrl.controllers.policy import ObjectiveSettings
from tdm_mbrl.data import EpisodeStore
from tdm_mbrl.envs import ModelBasedEnv
from tdm_mbrl.envs.pendulum import PendulumDynamics
from tdm_mbrl.envs.real import rollout
from tdm_mbrl.resume import LoopCheckpoint, ResumeError

ROOT = Path(__file__).resolve().parents[1]
linux_only = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="SIGKILL")


# ----------------------------------------------------------------------------- the pieces


def test_a_checkpoint_restores_parts_loop_values_and_every_random_stream(tmp_path):
    torch.manual_seed(0)
    np.random.seed(0)
    net = nn.Sequential(nn.Linear(3, 4), nn.Dropout(0.5))
    net.eval()
    opt = torch.optim.Adam(net.parameters(), lr=0.1)
    net[0].weight.sum().backward()
    opt.step()
    gen = torch.Generator().manual_seed(5)
    ckpt = LoopCheckpoint(tmp_path / "state" / "seed0", {"lr": 0.1, "model": {"n": 4}})
    written = ckpt.save({"net": net, "opt": opt, "gen": gen}, {"steps": 7, "curve": [1.5]})
    assert written["bytes"] == (tmp_path / "state" / "seed0" / "loop.pt").stat().st_size
    expected = (torch.rand(3), np.random.rand(), torch.rand(2, generator=gen))

    torch.manual_seed(1)  # a fresh process: other weights, other streams
    np.random.seed(1)
    net2 = nn.Sequential(nn.Linear(3, 4), nn.Dropout(0.5))
    opt2 = torch.optim.Adam(net2.parameters(), lr=0.1)
    gen2 = torch.Generator()
    loop = LoopCheckpoint(ckpt.directory, {"lr": 0.1, "model": {"n": 4}}).load(
        {"net": net2, "opt": opt2, "gen": gen2}
    )
    assert loop == {"steps": 7, "curve": [1.5]}
    assert torch.equal(net2[0].weight, net[0].weight) and not net2.training
    assert opt2.state_dict()["state"][0]["step"] == 1
    got = (torch.rand(3), np.random.rand(), torch.rand(2, generator=gen2))
    assert torch.equal(got[0], expected[0]) and got[1] == expected[1]
    assert torch.equal(got[2], expected[2])


def test_other_settings_or_parts_refuse_to_resume_and_change_nothing(tmp_path):
    net = nn.Linear(2, 1)
    LoopCheckpoint(tmp_path, {"sac": {"utd": 5}, "env": "A"}).save({"net": net}, {})
    fresh = nn.Linear(2, 1)
    before = fresh.weight.clone()
    with pytest.raises(ResumeError, match=r"other settings \(sac.utd: 5 -> 2\)"):
        LoopCheckpoint(tmp_path, {"sac": {"utd": 2}, "env": "A"}).load({"net": fresh})
    with pytest.raises(ResumeError, match="holds the parts"):
        LoopCheckpoint(tmp_path, {"sac": {"utd": 5}, "env": "A"}).load({"other": fresh})
    assert torch.equal(fresh.weight, before)
    (tmp_path / "loop.pt").write_bytes(b"not a checkpoint")
    with pytest.raises(ResumeError, match="unreadable"):
        LoopCheckpoint(tmp_path, {}).load({"net": fresh})


def test_an_in_memory_store_round_trips_through_its_state():
    store = EpisodeStore.in_memory(3, 1, {"env_id": "Pendulum-v1"}, capacity=8)
    store.extend(rollout("Pendulum-v1", "random", "0-2", max_steps=15))
    store.extend(rollout("Pendulum-v1", "random", "3", max_steps=9), tag=1)
    again = EpisodeStore.in_memory(3, 1)
    again.load_state_dict(store.state_dict())
    assert again.identity() == store.identity()
    assert (again.starts.tolist(), again.tags.tolist()) == (store.starts.tolist(), [0, 0, 0, 1])
    assert (again.steps == store.steps).all()
    gen = (torch.Generator().manual_seed(0), torch.Generator().manual_seed(0))
    a, b = (s.sample_windows(6, 4, g) for s, g in zip((store, again), gen, strict=True))
    assert (a == b).all()
    again.extend(rollout("Pendulum-v1", "random", "4", max_steps=5))  # still growable
    assert again.num_episodes == 5 and again.num_steps == 59
    with pytest.raises(ValueError, match="in-memory"):
        store.subset([0]).state_dict()


def test_a_planner_restored_mid_episode_acts_as_the_saved_one():
    agent = SACAgent("Pendulum-v1", SACSettings(hidden=16))
    settings = MPPISettings(horizon=4, num_samples=16, seed=3)

    def planner():
        env = ModelBasedEnv(PendulumDynamics(), "Pendulum-v1", context_length=6)
        return agent.planner(settings, env, ObjectiveSettings(prior_samples=2))

    obs = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.5]])
    saved, restored = planner(), planner()
    saved.reset(seeds=[3, 4])
    for _ in range(3):  # mid-episode: a context, a warm start and used generators
        action = saved(TensorDict({"observation": obs}, [2]))["action"]
        obs = obs + 0.1 * action.sum(-1, keepdim=True)
    restored.load_state_dict(saved.state_dict())
    for _ in range(3):
        a = saved(TensorDict({"observation": obs}, [2]))["action"]
        b = restored(TensorDict({"observation": obs}, [2]))["action"]
        assert torch.equal(a, b)
        obs = obs + 0.1 * a.sum(-1, keepdim=True)


# ----------------------------------------------------------------------------- kill tests

# plan_with_value's smoke run, one seed, a checkpoint after every 20-step episode.
PWV = ["examples/plan_with_value.py", "--preset", "quick", "--seeds", "0", "--threads", "1",
       "--checkpoint-every", "20"]  # fmt: skip
# mbpo's smoke run (a TorchRL collector), one seed of two 200-step episodes, evaluated and
# checkpointed at the end of each.
MBPO = ["examples/mbpo.py", "--preset", "quick", "--seeds", "0", "--threads", "1",
        "--logger", "", "--real-steps", "400", "--init-random-steps", "200",
        "--eval-every", "200"]  # fmt: skip


def _result(argv: list[str], out: Path) -> Path:
    name = "results/seed0.json" if "plan_with_value" in argv[0] else "results.json"
    return out / name


def _run(argv: list[str], out: Path, kill_at: tuple[int, float] | None = None) -> dict:
    """Run the example. With ``kill_at=(k, delay)``, SIGKILL it ``delay`` seconds after its
    k-th checkpoint appears, or the moment the next one does, whichever comes first: the kill
    then lands between checkpoints k and k+1 however fast this run goes (a kill timed from a
    reference run landed after the result once the reference had run beside another test).
    Returns its exit code and the seconds from its first checkpoint to each checkpoint."""
    loop_pt, result = out / "state" / "seed0" / "loop.pt", _result(argv, out)
    env = os.environ | {"PYTHONUNBUFFERED": "1"}
    with open(out.with_suffix(".log"), "ab") as log:
        proc = subprocess.Popen(
            [sys.executable, *argv, "--out-dir", str(out)],
            cwd=ROOT,
            stdout=log,
            stderr=log,
            env=env,
            start_new_session=True,  # its own group: a kill reaches every process it made
        )
        seen, times = None, []  # each save replaces the file, so a new inode is a new checkpoint
        while proc.poll() is None:
            try:
                inode = loop_pt.stat().st_ino
            except FileNotFoundError:
                inode = seen
            if inode != seen:
                seen = inode
                times.append(time.monotonic())
            if kill_at is not None and len(times) >= kill_at[0]:
                k, delay = kill_at
                if len(times) > k or time.monotonic() - times[k - 1] >= delay:
                    os.killpg(proc.pid, signal.SIGSTOP)  # frozen: it cannot write while we look
                    late = result.exists()
                    os.killpg(proc.pid, signal.SIGKILL)
                    assert not late, f"killed after the seed's result was written: {kill_at}"
                    break
            time.sleep(0.005)
        code = proc.wait(timeout=600)
    return {"code": code, "checkpoints": [t - times[0] for t in times]}


def _curve(argv: list[str], out: Path) -> tuple[dict, list]:
    """The seed's run and its evaluation curve: the planner's and the actor's returns
    (plan_with_value) or the actor's (mbpo) at every point."""
    run = json.loads(_result(argv, out).read_text())
    if "runs" in run:  # mbpo's results.json
        run = run["runs"][0]
        return run, [(p["steps"], p["returns"]) for p in run["curve"]]
    return run, [(p["steps"], p["planner"]["returns"], p["actor"]["returns"]) for p in run["curve"]]


def _reference(argv: list[str], out: Path) -> dict:
    """An uninterrupted run of ``argv`` into ``out``."""
    ref = _run(argv, out)
    assert ref["code"] == 0, out.with_suffix(".log").read_text()[-3000:]
    return ref | {"out": out}


@pytest.fixture(scope="module")
def pwv_reference(tmp_path_factory) -> dict:
    """One uninterrupted plan_with_value smoke run, shared by the tests of this module."""
    return _reference(PWV, tmp_path_factory.mktemp("pwv") / "ref")


def _kill_and_resume(
    tmp_path: Path, argv: list[str], fractions: list[float], ref: dict | None = None
) -> list[int]:
    """Kill a run at each fraction of the reference's span from its first checkpoint to its
    last, placed as that many seconds past the checkpoint before it, then run it again."""
    ref = ref or _reference(argv, tmp_path / "ref")
    ref_run, ref_curve = _curve(argv, ref["out"])
    assert ref_run["resumed_at"] == [] and len(ref_curve) >= 2
    marks = ref["checkpoints"]
    assert len(marks) >= 2, f"the reference saved {len(marks)} checkpoint(s): nothing between"
    killed_at = []
    for i, fraction in enumerate(fractions):
        out = tmp_path / f"k{i}"
        target = fraction * marks[-1]
        k = max(j for j, t in enumerate(marks, 1) if t <= target)
        r = _run(argv, out, kill_at=(k, target - marks[k - 1]))
        assert r["code"] == -signal.SIGKILL, f"ended before the kill: {r}"
        assert not _result(argv, out).exists()
        state = torch.load(out / "state" / "seed0" / "loop.pt", weights_only=True)  # whole
        killed_at.append(state["loop"]["steps"])
        r = _run(argv, out)  # the same command again
        assert r["code"] == 0, out.with_suffix(".log").read_text()[-3000:]
        # A save the kill interrupted left a temporary file; the next save removed it.
        assert not list((out / "state" / "seed0").glob(".*.tmp"))
        run, curve = _curve(argv, out)
        assert run["resumed_at"] == [killed_at[-1]], "it did not continue from the checkpoint"
        assert curve == ref_curve, f"killed at {killed_at[-1]} steps: the curves differ"
        assert run["cut_branches"] == ref_run["cut_branches"]
    print(f"\nkilled at real steps {killed_at}; every resumed curve equals the uninterrupted one")
    return killed_at


@linux_only
@pytest.mark.slow  # three processes (about 30 s): CI's slow suite; the in-process tests above stay
def test_a_killed_plan_with_value_seed_resumes_to_the_same_curve(tmp_path, pwv_reference):
    fraction = float(np.random.default_rng(34).uniform(0.0, 0.6))
    _kill_and_resume(tmp_path, PWV, [fraction], pwv_reference)


@linux_only
@pytest.mark.slow
def test_plan_with_value_killed_at_random_points_resumes_to_the_same_curve(tmp_path, pwv_reference):
    fractions = np.random.default_rng(35).uniform(0.0, 0.8, size=5).tolist()
    _kill_and_resume(tmp_path, PWV, fractions, pwv_reference)


# Slow (three processes of a TorchRL collector loop, about 25 s); the default suite kills
# plan_with_value, and both loops resume through the same LoopCheckpoint.
@linux_only
@pytest.mark.slow
def test_a_killed_mbpo_seed_resumes_to_the_same_curve(tmp_path):
    fraction = float(np.random.default_rng(36).uniform(0.0, 0.6))
    _kill_and_resume(tmp_path, MBPO, [fraction])


@linux_only
@pytest.mark.slow
def test_mbpo_killed_at_random_points_resumes_to_the_same_curve(tmp_path):
    fractions = np.random.default_rng(37).uniform(0.0, 0.8, size=4).tolist()
    _kill_and_resume(tmp_path, MBPO, fractions)


@linux_only
@pytest.mark.slow  # the default suite's budget
def test_a_changed_setting_refuses_to_resume_in_one_line(tmp_path, pwv_reference):
    out = tmp_path / "run"
    shutil.copytree(pwv_reference["out"], out)  # a finished seed and its last checkpoint
    before = (out / "state" / "seed0" / "loop.pt").read_bytes()
    proc = subprocess.run(
        [sys.executable, *PWV, "--sac.utd", "2", "--out-dir", str(out)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode != 0
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("error: cannot resume from") and "sac.utd: 1 -> 2" in last
    assert "Traceback" not in proc.stderr
    assert (out / "state" / "seed0" / "loop.pt").read_bytes() == before  # nothing touched
