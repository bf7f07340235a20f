"""Fault suite: SIGKILLed ``collect`` and ``train`` resume to exactly the uninterrupted result
and leave no process behind; damaged stores and checkpoints fail clearly and lose nothing.

The kill tests drive the CLI through a helper process (this file run as
``python tests/test_faults.py --driver``). It imports the package once and forks every run of
``tdm_mbrl.__main__.main(argv)`` from that warm process, which is ``python -m tdm_mbrl``
without paying three seconds of imports per run; the slow variant execs the real
``python -m tdm_mbrl collect`` instead. The driver is a child subreaper, so the workers of a
killed run are reparented to it (it reaps them) and never leak into the test session. To
kill, it freezes the run with SIGSTOP, lists its descendants from ``/proc`` (the run cannot
fork while stopped, so the list is exact; start times tell a reused pid apart), SIGKILLs it,
and reports which descendants are still alive after a grace period: the orphans.
"""

from __future__ import annotations

import atexit
import json
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import traceback
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch

from tdm_mbrl.__main__ import main as cli
from tdm_mbrl.baselines import MLPDynamics
from tdm_mbrl.data import EpisodeStore, load_dataset
from tdm_mbrl.dynamics import CHECKPOINT_FORMAT, DynamicsModel, load_checkpoint
from tdm_mbrl.envs import collect
from tdm_mbrl.world_model import TransformerWorldModel, WorldModelConfig

ROOT = Path(__file__).resolve().parents[1]
linux_only = pytest.mark.skipif(
    not sys.platform.startswith("linux"), reason="reads /proc and forks the CLI"
)

# ----------------------------------------------------------------------------- /proc helpers


def _stat(pid: int) -> tuple[str, int, int] | None:
    """(state, ppid, start time) of process ``pid`` from /proc, None once it is gone."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            text = f.read()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2 :].split()  # the name in parentheses may hold spaces
    return fields[0], int(fields[1]), int(fields[19])


def _descendants(root: int) -> list[tuple[int, int]]:
    """Live (not zombie) descendants of ``root`` as (pid, start time)."""
    table = {}
    for name in os.listdir("/proc"):
        if name.isdigit() and (st := _stat(int(name))) is not None and st[0] not in "ZX":
            table[int(name)] = st
    out, frontier = [], [root]
    while frontier:
        parent = frontier.pop()
        for pid, (_, ppid, start) in table.items():
            if ppid == parent:
                out.append((pid, start))
                frontier.append(pid)
    return out


def _cmdline(pid: int) -> str:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read().replace(b"\0", b" ").decode(errors="replace").strip()
    except OSError:
        return ""


def _alive(pid: int, start: int) -> bool:
    st = _stat(pid)
    return st is not None and st[2] == start and st[0] not in "ZX"


# ----------------------------------------------------------------------------- the driver


class _Run:
    """A run of the CLI: forked from the driver (``main(argv)``) or the real ``python -m``."""

    def __init__(self, cli_main: Callable, argv: list[str], log: str, real: bool) -> None:
        self.code: int | None = None
        if real:
            with open(log, "ab") as f:
                self.proc: subprocess.Popen | None = subprocess.Popen(
                    [sys.executable, "-m", "tdm_mbrl", *argv],
                    stdin=subprocess.DEVNULL,
                    stdout=f,
                    stderr=f,
                    cwd=ROOT,
                )
            self.pid = self.proc.pid
            return
        self.proc = None
        sys.stdout.flush()  # or the child would flush the driver's buffer a second time
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:
            code = 1
            try:
                fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
                os.dup2(fd, 1)
                os.dup2(fd, 2)
                os.dup2(os.open(os.devnull, os.O_RDONLY), 0)
                sys.argv = ["python -m tdm_mbrl", *argv]
                code = cli_main(argv)
            except SystemExit as err:  # the parser (a usage error)
                code = err.code if isinstance(err.code, int) else 1
            except BaseException:
                traceback.print_exc()
            finally:
                # What a normal interpreter exit runs (multiprocessing's finalizers among
                # them), then out without unwinding into the driver.
                atexit._run_exitfuncs()
                sys.stdout.flush()
                sys.stderr.flush()
                os._exit(code)
        self.pid = pid

    def poll(self) -> int | None:
        """The exit code (negative: killed by that signal) once the run has ended."""
        if self.code is None:
            if self.proc is not None:
                self.code = self.proc.poll()
            else:
                pid, status = os.waitpid(self.pid, os.WNOHANG)
                if pid:
                    self.code = os.waitstatus_to_exitcode(status)
        return self.code

    def wait(self, timeout: float) -> int:
        deadline = time.monotonic() + timeout
        while self.poll() is None:
            if time.monotonic() > deadline:  # a hung run: kill it, then wait for that
                os.kill(self.pid, signal.SIGKILL)
                deadline = float("inf")
            time.sleep(0.002)
        return self.code


def _progress_episodes(path: Path) -> int:
    try:
        return int(json.loads((path / "progress.json").read_text())["episodes"])
    except (OSError, ValueError, KeyError):
        return -1


def _serve(req: dict, cli_main: Callable) -> dict:
    """One request: run ``argv`` (``main(argv)`` forked, or ``python -m tdm_mbrl`` if
    ``real``); with ``kill``, SIGKILL it ``after`` seconds past its trigger: ``file`` exists,
    the progress.json of ``store`` counts ``episodes``, a ``worker`` process runs, or (none
    given) the start. Reports the exit ``code``, the killed run's descendants (``tree``) and
    those still alive ``grace`` seconds after its death (``orphans``)."""
    t0 = time.monotonic()
    run = _Run(cli_main, req["argv"], req["log"], req.get("real", False))
    kill = req.get("kill")
    out: dict[str, Any] = {"pid": run.pid, "killed": False, "tree": [], "orphans": []}
    if kill is not None:
        deadline = t0 + kill.get("timeout", 120.0)
        while run.poll() is None and time.monotonic() < deadline:
            if "file" in kill and os.path.exists(kill["file"]):
                break
            if "episodes" in kill and _progress_episodes(Path(kill["store"])) >= kill["episodes"]:
                break
            if kill.get("worker") and any(
                "resource_tracker" not in _cmdline(p) for p, _ in _descendants(run.pid)
            ):
                break
            if not any(k in kill for k in ("file", "episodes", "worker")):
                break
            time.sleep(0.002)
        time.sleep(kill.get("after", 0.0))
        if run.poll() is None:
            # Frozen, the run cannot fork: the list of its descendants is exact.
            os.kill(run.pid, signal.SIGSTOP)
            for _ in range(2000):
                st = _stat(run.pid)
                if st is None or st[0] in "TtZX":
                    break
                time.sleep(0.0005)
            tree = _descendants(run.pid)
            os.kill(run.pid, signal.SIGKILL)
            out["killed_at"] = time.monotonic() - t0
            out["tree"] = tree
            # A forked worker has the run's command line; the resource tracker its own.
            out["workers"] = sum("resource_tracker" not in _cmdline(p) for p, _ in tree)
    code = run.wait(req.get("timeout", 300.0))
    out["code"] = code
    out["killed"] = code == -signal.SIGKILL and "killed_at" in out
    dead = time.monotonic()
    grace = req.get("grace", 2.0)

    def left() -> set[tuple[int, int]]:
        # Anything still alive under this subreaper came from the run. Besides the workers
        # that is multiprocessing's resource tracker (torchrl sets the start method to spawn,
        # so tqdm's lock starts one), which exits by itself once its parent is gone.
        return {p for p in out["tree"] if _alive(*p)} | set(_descendants(os.getpid()))

    while (orphans := left()) and time.monotonic() - dead < grace:
        time.sleep(0.002)
    out["death_s"] = time.monotonic() - dead
    out["orphans"] = sorted(orphans)
    for pid, _ in orphans:  # clean up, so one failure does not disturb the next run
        os.kill(pid, signal.SIGKILL)
    t_reap = time.monotonic()
    while time.monotonic() - t_reap < 5.0:
        try:
            if os.waitpid(-1, os.WNOHANG)[0] == 0:
                time.sleep(0.002)
        except ChildProcessError:  # nothing left to reap
            break
    out["elapsed"] = time.monotonic() - t0
    return out


def _driver() -> None:
    import ctypes

    ctypes.CDLL(None, use_errno=True).prctl(36, ctypes.c_ulong(1))  # PR_SET_CHILD_SUBREAPER
    # Everything the runs import, so that each fork starts warm.
    import torchrl.record.loggers  # noqa: F401  (the train command's CSVLogger)

    import tdm_mbrl.cache  # noqa: F401
    import tdm_mbrl.envs.real  # noqa: F401
    import tdm_mbrl.evaluate  # noqa: F401
    import tdm_mbrl.train  # noqa: F401

    print("ready", flush=True)
    for line in sys.stdin:
        try:
            reply = _serve(json.loads(line), cli)
        except Exception:
            reply = {"error": traceback.format_exc()}
        print(json.dumps(reply), flush=True)


class Driver:
    def __init__(self) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, __file__, "--driver"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
            cwd=ROOT,
        )
        ready = self.proc.stdout.readline()
        assert ready.strip() == "ready", f"the test driver did not start: {ready!r}"

    def run(self, argv: list, log: Path, **kw: Any) -> dict:
        """Run ``python -m tdm_mbrl *argv`` (see :func:`_serve` for ``kill``, ``real``...)."""
        req = {"argv": [str(a) for a in argv], "log": str(log), **kw}
        self.proc.stdin.write(json.dumps(req, default=str) + "\n")
        self.proc.stdin.flush()
        line = self.proc.stdout.readline()
        assert line, "the test driver died"
        reply = json.loads(line)
        assert "error" not in reply, reply["error"]
        return reply

    def close(self) -> None:
        self.proc.stdin.close()
        self.proc.wait(timeout=30)


@pytest.fixture(scope="module")
def driver():
    d = Driver()
    yield d
    d.close()


# ----------------------------------------------------------------------------- stores


def _store_files(path: Path) -> dict[str, bytes]:
    return {
        str(f.relative_to(path)): f.read_bytes() for f in sorted(path.rglob("*")) if f.is_file()
    }


def _committed(path: Path) -> dict[str, Any]:
    """Every committed row of the store at ``path``, read from its files directly (not
    through EpisodeStore): steps/*.npy rows 0..S-1, episodes/*.npy rows 0..E-1."""
    progress = json.loads((path / "progress.json").read_text())
    out: dict[str, Any] = {"progress": progress}
    out["identity"] = json.loads((path / "meta.json").read_text())["identity"]
    for group, rows in (("steps", progress["steps"]), ("episodes", progress["episodes"])):
        for f in sorted((path / group).glob("*.npy")):
            out[f"{group}/{f.name}"] = np.load(f)[:rows]
    return out


def _same_store(a: dict, b: dict) -> list[str]:
    """The keys where two committed stores differ (empty: identical)."""
    if set(a) != set(b):
        return [f"files {sorted(set(a) ^ set(b))}"]
    diffs = [k for k in ("progress", "identity") if a[k] != b[k]]
    for k in sorted(set(a) - {"progress", "identity"}):
        if a[k].dtype != b[k].dtype or not np.array_equal(a[k], b[k]):
            diffs.append(k)
    return diffs


def _is_prefix(part: dict, ref: dict) -> bool:
    """Whether the committed rows of ``part`` are the first rows of ``ref``."""
    return all(
        np.array_equal(part[k], ref[k][: len(part[k])])
        for k in ref
        if k not in ("progress", "identity")
    )


# ----------------------------------------------------------------------------- kill collect

# 32 trajectories of 40 steps, committed every 4: kills land before, between and after commits.
N_TRAJ, HORIZON, CHUNK = 32, 40, 4
COLLECT = ["collect", "--env", "Pendulum-v1", "--num-trajectories", N_TRAJ]
COLLECT += ["--horizon", HORIZON, "--workers", 2, "--chunk-size", CHUNK]
# What a killed store may hold besides its own files: write_json's temporary copy of
# progress.json, named by the killed pid (EpisodeStore.open never reads it; the next commit
# removes it).
HARMLESS = re.compile(r"\.progress\.json\.\d+\.[0-9a-f]+\.tmp")


def _kill_collect(
    driver: Driver, tmp_path: Path, points: int, seed: int, real: bool, resume_real: int = 0
) -> dict:
    """SIGKILL ``collect`` at ``points`` seeded random moments, check what is left, resume it
    and compare with an uninterrupted run; returns the counts."""
    ref_dir = tmp_path / "ref" / "store"
    ref_run = driver.run([*COLLECT, "--out", ref_dir], tmp_path / "ref.log")
    assert ref_run["code"] == 0 and not ref_run["orphans"], ref_run
    ref = _committed(ref_dir)
    assert ref["progress"]["episodes"] == N_TRAJ
    rng = np.random.default_rng(seed)
    duration = ref_run["elapsed"]
    n = {"tried": 0, "killed": 0, "absent": 0, "partial": 0, "identical": 0, "orphans": 0}
    n.update(leftover_tmp=0, create_leftovers=0, max_death_s=0.0)
    problems: list[str] = []
    for i in range(points):
        parent = tmp_path / f"k{i}"
        parent.mkdir()
        out = parent / "store"
        log = parent / "collect.log"
        # Mostly once a random number of episodes is committed (every state of the store),
        # sometimes at a random moment from the start (the imports, create(), the workers'
        # start-up).
        if rng.random() < 0.25:
            kill = {"after": float(rng.uniform(0, 5.0 if real else duration))}
        else:
            kill = {"store": str(out), "episodes": int(rng.integers(0, N_TRAJ // CHUNK) * CHUNK)}
            # Within about a chunk's time of that commit (the duration holds the start-up
            # too): a longer wait lets a late point's collect finish before the kill.
            kill["after"] = float(rng.uniform(0, duration / (4 * N_TRAJ // CHUNK)))
        r = driver.run([*COLLECT, "--out", out], log, kill=kill, real=real, grace=1.0)
        n["tried"] += 1
        n["killed"] += r["killed"]
        n["orphans"] += len(r["orphans"])
        n["max_death_s"] = max(n["max_death_s"], r["death_s"])
        if not r["killed"] and r["code"] != 0:
            problems.append(f"point {i}: collect failed ({r}): {log.read_text()[-2000:]}")
            continue
        leftovers = [p.name for p in parent.iterdir() if p.name not in ("store", "collect.log")]
        n["create_leftovers"] += bool(leftovers)  # a killed create()'s temporary folder
        if not out.exists():
            n["absent"] += 1
        else:
            names = set(_store_files(out))
            extra = names - set(_store_files(ref_dir))
            harmless = {name for name in extra if HARMLESS.fullmatch(name)}
            n["leftover_tmp"] += len(harmless)
            if extra - harmless:
                problems.append(f"point {i}: unexpected files {sorted(extra - harmless)}")
            try:
                EpisodeStore.open(out)  # opens, and its index agrees with its steps
                part = _committed(out)  # progress.json is always whole JSON
            except Exception as err:
                problems.append(f"point {i}: the killed store does not open: {err!r}")
                continue
            if not _is_prefix(part, ref):
                problems.append(f"point {i}: committed rows differ from the reference")
            n["partial"] += 0 < part["progress"]["episodes"] < N_TRAJ
        again = driver.run([*COLLECT, "--out", out], log, real=i < resume_real)
        if again["code"] != 0 or again["orphans"]:
            problems.append(f"point {i}: resume failed ({again}): {log.read_text()[-2000:]}")
            continue
        diffs = _same_store(_committed(out), ref)
        n["identical"] += not diffs
        if diffs:
            problems.append(f"point {i} (kill {kill}): resumed store differs in {diffs}")
    print(f"\ncollect kills: {n}")
    assert not problems, "\n".join(problems)
    return n


@linux_only
@pytest.mark.slow  # with its 30-kill version; the default run kills training, saves, workers
def test_killed_collect_resumes_identically_and_leaves_no_orphan(driver, tmp_path):
    n = _kill_collect(driver, tmp_path, points=5, seed=20240601, real=False)
    assert n["orphans"] == 0 and n["identical"] == n["tried"] == 5
    assert n["killed"] >= 3  # most kills land while collect runs, not after it finished


@linux_only
@pytest.mark.slow
def test_killed_real_collect_command_30_times(driver, tmp_path):
    n = _kill_collect(driver, tmp_path, points=30, seed=7, real=True, resume_real=5)
    assert n["orphans"] == 0 and n["identical"] == n["tried"] == 30
    assert n["partial"] >= 5  # resumed from the middle, not only from nothing or the end


@linux_only
def test_worker_does_not_outlive_a_killed_collect(driver, tmp_path):
    """One trajectory of 200k steps per process: a worker that only checked getppid between
    tasks would run on for seconds after its parent was killed."""
    argv = ["collect", "--num-trajectories", 2, "--horizon", 200_000, "--workers", 2]
    argv += ["--out", tmp_path / "store"]
    r = driver.run(argv, tmp_path / "log", kill={"worker": True, "after": 0.3}, grace=1.0)
    assert r["killed"] and r["workers"] == 1, r  # the kill hit one running worker
    assert r["orphans"] == [], f"worker still alive {r['death_s']:.2f} s after the kill: {r}"
    print(f"\nworker gone {r['death_s'] * 1e3:.1f} ms after its parent's SIGKILL")


def _kill_during_create(path: Path) -> None:
    """Run EpisodeStore.create in a forked child that SIGKILLs itself mid-way (writing
    progress.json, after the arrays exist)."""
    pid = os.fork()
    if pid == 0:
        import tdm_mbrl.data as data

        def die(file: Any, obj: Any) -> None:
            if Path(file).name == "progress.json":
                os.kill(os.getpid(), signal.SIGKILL)
            real_write_json(file, obj)

        real_write_json = data.write_json
        data.write_json = die
        try:
            EpisodeStore.create(path, 3, 1, capacity=64)
        finally:
            os._exit(1)  # not reached: the kill comes first
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == -signal.SIGKILL


@linux_only
def test_collect_after_a_killed_create_starts_afresh(tmp_path):
    path = tmp_path / "parent" / "store"
    _kill_during_create(path)
    assert not path.exists()  # the store appears in one rename or not at all
    store = collect("Pendulum-v1", 3, horizon=5, num_workers=1, progress=False, path=path)
    assert store.num_episodes == 3 and load_dataset(path).num_steps == 15


@linux_only
def test_the_next_create_removes_what_a_killed_create_left(tmp_path):
    path = tmp_path / "parent" / "store"
    _kill_during_create(path)
    left = list(path.parent.iterdir())  # the killed create's hidden folder, named by its pid
    assert len(left) == 1 and left[0].name.startswith(".store.creating-")
    EpisodeStore.create(path, 3, 1, capacity=64)
    assert [p.name for p in path.parent.iterdir()] == ["store"]


# ----------------------------------------------------------------------------- kill train


@pytest.fixture(scope="module")
def pendulum_store(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("data") / "pendulum"
    collect("Pendulum-v1", 12, horizon=30, num_workers=1, progress=False, path=path)
    return path


VAL_EVERY = 2
TINY = ["--model.n-layer", 1, "--model.n-embd", 16, "--model.n-head", 2]
TINY += ["--model.context-length", 8, "--train.batch-size", 4]


def _final_model(out: Path) -> tuple[Path, dict]:
    """The train-or-load cache entry in ``out``: the weights the train command ends with
    (last.pt and best.pt are training checkpoints, not the result)."""
    found = sorted(out.glob("TransformerWorldModel-*.pt"))
    assert len(found) == 1, f"expected one cached model in {out}, found {found}"
    return found[0], load_checkpoint(found[0])


def _kill_train(
    driver: Driver, tmp_path: Path, data: Path, fractions: list[float], steps: int
) -> dict:
    """SIGKILL ``train`` once its first last.pt exists and then ``fraction`` of an
    uninterrupted run's time later; resume it with --train.resume and compare the final
    weights."""
    argv = ["train", "--data", data, "--train.steps", steps, "--train.val-every", VAL_EVERY, *TINY]
    ref_out = tmp_path / "ref"
    r = driver.run([*argv, "--out", ref_out], tmp_path / "ref.log")
    assert r["code"] == 0, (tmp_path / "ref.log").read_text()[-3000:]
    ref_path, ref = _final_model(ref_out)
    n = {"tried": 0, "identical": 0, "stray_tmp": 0, "killed_at_steps": []}
    for i, fraction in enumerate(fractions):
        out, log = tmp_path / f"k{i}", tmp_path / f"k{i}.log"
        kill = {"file": str(out / "last.pt"), "after": fraction * r["elapsed"]}
        r = driver.run([*argv, "--out", out], log, kill=kill)
        assert r["killed"], f"training ended before the kill: {r}"
        assert not list(out.glob("TransformerWorldModel-*.pt")), "killed after the end"
        step = load_checkpoint(out / "last.pt")["train_state"]["step"]  # whole: atomic save
        assert VAL_EVERY <= step < steps and step % VAL_EVERY == 0
        n["killed_at_steps"].append(step)
        n["stray_tmp"] += len(list(out.glob(".*.tmp")))  # a save the kill interrupted
        # Training from scratch gives the same weights too; a mark in the history that
        # last.pt carries forward shows that the rerun really continued from it.
        ckpt = torch.load(out / "last.pt", weights_only=True)
        ckpt["train_state"]["history"]["resumed_from"] = step
        torch.save(ckpt, out / "last.tmp")
        os.replace(out / "last.tmp", out / "last.pt")
        r = driver.run([*argv, "--out", out, "--train.resume"], log)
        assert r["code"] == 0, log.read_text()[-3000:]
        printed = [x for x in log.read_text().splitlines() if x.startswith("{")]
        assert json.loads(printed[-1])["reused"] is False
        path, got = _final_model(out)
        assert got["extra"]["history"].get("resumed_from") == step, "did not resume"
        assert path.name == ref_path.name  # the same cache key: resume is not in it
        assert got["state_dict"].keys() == ref["state_dict"].keys()
        differ = [
            k for k, v in ref["state_dict"].items() if not torch.equal(v, got["state_dict"][k])
        ]
        assert not differ, f"resumed from step {step}, weights differ in {differ}"
        # Every loss of the run is the same too, those before the kill and those after.
        assert got["extra"]["history"]["train_loss"] == ref["extra"]["history"]["train_loss"]
        assert got["extra"]["history"]["val_loss"] == ref["extra"]["history"]["val_loss"]
        n["tried"] += 1
        n["identical"] += 1
    print(f"\ntrain kills: {n}")
    return n


@linux_only
def test_killed_training_resumes_to_the_same_weights(driver, tmp_path, pendulum_store):
    n = _kill_train(driver, tmp_path, pendulum_store, fractions=[0.0], steps=10)
    assert n["identical"] == n["tried"] == 1


@linux_only
@pytest.mark.slow
def test_killed_training_resumes_from_random_points(driver, tmp_path, pendulum_store):
    fractions = np.random.default_rng(3).uniform(0.0, 0.7, size=6).tolist()
    n = _kill_train(driver, tmp_path, pendulum_store, fractions=fractions, steps=40)
    assert n["identical"] == n["tried"] == 6


# ----------------------------------------------------------------------------- bad stores


def _edit_json(name: str, **changes: Any) -> Callable[[Path], None]:
    def edit(path: Path) -> None:
        obj = json.loads((path / name).read_text())
        (path / name).write_text(json.dumps({**obj, **changes}))

    return edit


def _truncate(rel: str) -> Callable[[Path], None]:
    def damage(path: Path) -> None:
        data = (path / rel).read_bytes()
        (path / rel).write_bytes(data[: len(data) // 2])

    return damage


def _garbage(rel: str, start: int = 0, stop: int | None = None) -> Callable[[Path], None]:
    def damage(path: Path) -> None:
        data = bytearray((path / rel).read_bytes())
        stop_ = len(data) if stop is None else stop
        data[start:stop_] = np.random.default_rng(0).bytes(stop_ - start)
        (path / rel).write_bytes(bytes(data))

    return damage


def _progress(steps: int, episodes: int) -> Callable[[Path], None]:
    return lambda path: (path / "progress.json").write_text(
        json.dumps({"steps": steps, "episodes": episodes})
    )


# 12 episodes of 30 steps: 360 steps, and the arrays hold exactly that many rows.
BAD_STORES = {
    "truncated steps file": (_truncate("steps/observation.npy"), "observation.npy"),
    "garbage steps file": (_garbage("steps/action.npy"), "action.npy cannot be read"),
    "garbage npy header": (_garbage("steps/next_reward.npy", 8, 60), "next_reward.npy"),
    "truncated episode index": (_truncate("episodes/length.npy"), "length.npy"),
    "meta.json obs_dim wrong": (_edit_json("meta.json", obs_dim=4), r"rows of shape \(4,\)"),
    "meta.json action_dim wrong": (_edit_json("meta.json", action_dim=2), r"shape \(2,\)"),
    "meta.json another format": (_edit_json("meta.json", format="x/9"), "format 'x/9'"),
    "meta.json missing": (lambda p: (p / "meta.json").unlink(), "meta.json is missing|no meta"),
    "progress.json missing": (lambda p: (p / "progress.json").unlink(), "progress.json is miss"),
    "progress.json not JSON": (lambda p: (p / "progress.json").write_text('{"st'), "corrupt"),
    "progress.json more steps": (_progress(400, 12), "at least 400 rows"),
    "progress.json more episodes": (_progress(360, 13), "at least 13 rows"),
    "progress.json fewer episodes": (_progress(360, 11), "episode index and steps disagree"),
    "steps file missing": (lambda p: (p / "steps" / "step.npy").unlink(), "step.npy is missing"),
    "steps file of another dtype": (
        lambda p: np.save(p / "steps/episode.npy", np.load(p / "steps/episode.npy").astype("i4")),
        "episode.npy holds int32",
    ),
}


def _expect_error(call: Callable[[], Any], pattern: str) -> str | None:
    """None if ``call`` raises a one-line ValueError matching ``pattern``, else what it did."""
    import re

    try:
        call()
    except ValueError as err:
        msg = str(err)
        if "\n" in msg or not re.search(pattern, msg):
            return f"unclear error {msg!r}"
        return None
    except Exception as err:
        return f"{type(err).__name__}: {err} (not a ValueError)"
    return "no error"


def _expect_cli_error(capsys, argv: list, pattern: str) -> str | None:
    import re

    capsys.readouterr()
    code = cli([str(a) for a in argv])
    err = capsys.readouterr().err.strip()
    if code != 2 or not err.startswith("error: ") or "\n" in err or not re.search(pattern, err):
        return f"CLI exit {code}, stderr {err[-300:]!r}"
    return None


def test_damaged_store_gives_a_clear_error_and_loses_nothing(tmp_path, pendulum_store, capsys):
    """Every damage is named by open(), load_dataset(), a resumed collect and train; the
    files are byte-identical afterwards (a failed open or resume never repairs or rewrites)."""
    resume = ["collect", "--num-trajectories", 12, "--horizon", 30, "--workers", 1]
    train = ["train", "--out", tmp_path / "o", "--train.steps", 1]  # 1 step: should it start
    problems, clear = [], 0
    for name, (damage, pattern) in BAD_STORES.items():
        path = tmp_path / name.replace(" ", "_")
        shutil.copytree(pendulum_store, path)
        damage(path)
        before = _store_files(path)
        bad = [
            _expect_error(lambda p=path: EpisodeStore.open(p), pattern),
            _expect_error(lambda p=path: load_dataset(p), pattern),
            _expect_error(lambda p=path: collect("Pendulum-v1", 12, 30, path=p), pattern),
            _expect_cli_error(capsys, [*resume, "--out", path], pattern),
            _expect_cli_error(capsys, [*train, "--data", path], pattern),
        ]
        bad = [b for b in bad if b]
        if _store_files(path) != before:
            bad.append("the files changed")
        clear += not bad
        problems += [f"{name}: {b}" for b in bad]
    print(f"\nbad stores tried {len(BAD_STORES)}, clear errors {clear}")
    assert not problems, "\n".join(problems)
    assert not (tmp_path / "o").exists()  # no training started on a damaged store


def _damaged_copy(src: Path, dst: Path, damage: Callable[[Path], None]) -> Path:
    shutil.copytree(src, dst)
    damage(dst)
    return dst


def test_progress_json_not_an_object_is_a_clear_error(tmp_path, pendulum_store):
    path = _damaged_copy(
        pendulum_store, tmp_path / "s", lambda p: (p / "progress.json").write_text("[360, 12]")
    )
    with pytest.raises(ValueError, match="progress.json"):
        EpisodeStore.open(path)


@pytest.mark.parametrize("steps", [None, "many"])
def test_progress_json_with_a_non_integer_count_is_a_clear_error(tmp_path, pendulum_store, steps):
    path = _damaged_copy(pendulum_store, tmp_path / "s", _progress(steps, 12))
    with pytest.raises(ValueError, match="progress.json"):
        EpisodeStore.open(path)


def test_meta_json_without_obs_dim_is_a_clear_error(tmp_path, pendulum_store):
    def drop(path: Path) -> None:
        meta = json.loads((path / "meta.json").read_text())
        del meta["obs_dim"]
        (path / "meta.json").write_text(json.dumps(meta))

    with pytest.raises(ValueError, match="meta.json"):
        EpisodeStore.open(_damaged_copy(pendulum_store, tmp_path / "s", drop))


def test_inconsistent_episode_index_is_detected(tmp_path, pendulum_store):
    def shift(path: Path) -> None:
        start = np.load(path / "episodes" / "start.npy", mmap_mode="r+")
        start[3] += 7  # episode 3 now overlaps episode 4
        start.flush()

    with pytest.raises(ValueError, match="corrupt"):
        EpisodeStore.open(_damaged_copy(pendulum_store, tmp_path / "s", shift))


@pytest.mark.parametrize("rel", ["steps/observation.npy", "steps/next_done.npy"])
def test_writable_open_of_a_truncated_store_fails_and_changes_nothing(
    tmp_path, pendulum_store, rel
):
    path = _damaged_copy(pendulum_store, tmp_path / "s", _truncate(rel))
    before = _store_files(path)
    try:
        with pytest.raises(ValueError, match=Path(rel).name):
            EpisodeStore.open(path, writable=True)
    finally:
        assert _store_files(path) == before, "the writable open rewrote the damaged file"


def test_cli_reports_the_store_damage_open_does_not_name(tmp_path, pendulum_store, capsys):
    """The CLI passes the store's own error on as one line with exit 2, and leaves the files
    alone."""
    path = _damaged_copy(
        pendulum_store, tmp_path / "s", lambda p: (p / "progress.json").write_text("[1]")
    )
    before = _store_files(path)
    resume = ["collect", "--num-trajectories", 12, "--horizon", 30, "--workers", 1, "--out", path]
    assert _expect_cli_error(capsys, resume, "progress.json is corrupt: not a JSON object") is None
    train = ["train", "--data", path, "--out", tmp_path / "o", "--train.steps", 1]
    assert _expect_cli_error(capsys, train, "progress.json is corrupt: not a JSON object") is None
    assert _store_files(path) == before


# ----------------------------------------------------------------------------- bad checkpoints


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory) -> dict[str, Path]:
    """A real TransformerWorldModel checkpoint and one of another kind (MLPDynamics)."""
    root = tmp_path_factory.mktemp("ckpt")
    torch.manual_seed(0)
    cfg = WorldModelConfig(obs_dim=3, action_dim=1, n_layer=1, n_embd=16, n_head=2)
    TransformerWorldModel(cfg).save(root / "transformer.pt")
    MLPDynamics(3, 1, hidden=8, layers=1).save(root / "mlp.pt")
    return {"transformer": root / "transformer.pt", "mlp": root / "mlp.pt"}


def _ckpt_edit(**changes: Any) -> Callable[[Path, Path], None]:
    def make(good: Path, path: Path) -> None:
        ckpt = torch.load(good, weights_only=True)
        torch.save({**ckpt, **changes}, path)

    return make


BAD_CHECKPOINTS: dict[str, tuple[Callable[[Path, Path], None], str]] = {
    "truncated": (
        lambda good, p: p.write_bytes(good.read_bytes()[: good.stat().st_size // 2]),
        "not a readable checkpoint",
    ),
    "not a torch file": (lambda good, p: p.write_text("step,loss\n1,0.5\n"), "not a readable"),
    "empty file": (lambda good, p: p.write_bytes(b""), "not a readable checkpoint"),
    "garbage bytes": (
        lambda good, p: p.write_bytes(np.random.default_rng(0).bytes(good.stat().st_size)),
        "not a readable checkpoint",
    ),
    "a bare tensor": (lambda good, p: torch.save(torch.zeros(3), p), "no 'format' entry"),
    "another format": (_ckpt_edit(format="tdm_mbrl.TransformerWorldModel/1"), "its format is"),
    "an older version": (
        _ckpt_edit(format="tdm_mbrl.checkpoint/1"),
        "of format 'tdm_mbrl.checkpoint/1', and this code reads .*: retrain the model",
    ),
    "no format version": (
        lambda good, p: torch.save(
            {k: v for k, v in torch.load(good, weights_only=True).items() if k != "format"}, p
        ),
        "without a format version .*: retrain the model",
    ),
    "no state_dict": (
        lambda good, p: torch.save(
            {k: v for k, v in torch.load(good, weights_only=True).items() if k != "state_dict"}, p
        ),
        r"incomplete .* no \['state_dict'\]",
    ),
    "state_dict not a dict": (_ckpt_edit(state_dict=[1, 2]), "'state_dict' is a list"),
    "kind not a string": (_ckpt_edit(kind=["TransformerWorldModel"]), "'kind' is a list"),
    "unknown kind": (_ckpt_edit(kind="GhostModel"), "not a known DynamicsModel"),
    "weights of another size": (
        _ckpt_edit(config={**WorldModelConfig(3, 1, n_layer=1, n_embd=32, n_head=2).__dict__}),
        "does not match its config",
    ),
    "a folder": (lambda good, p: p.mkdir(), "is a folder, not a checkpoint"),
}


def test_bad_checkpoint_gives_a_clear_error(tmp_path, checkpoints, pendulum_store, capsys):
    """Each bad file fails in load_checkpoint / TransformerWorldModel.load / the evaluate
    command with one line naming the problem, and is left as it was."""
    problems, clear = [], 0
    cases = dict(BAD_CHECKPOINTS)
    # The one checkpoint every loader reads fine but that is not a transformer.
    cases["MLPDynamics checkpoint"] = (
        lambda good, p: shutil.copy(checkpoints["mlp"], p),
        "kind MLPDynamics, not TransformerWorldModel",
    )
    for name, (make, pattern) in cases.items():
        path = tmp_path / f"{name.replace(' ', '_')}.pt"
        make(checkpoints["transformer"], path)
        before = path.read_bytes() if path.is_file() else None
        loaders = [lambda p=path: TransformerWorldModel.load(p)]
        if name != "MLPDynamics checkpoint":  # DynamicsModel.load takes any kind
            loaders.append(lambda p=path: DynamicsModel.load(p))
        bad = [_expect_error(load, pattern) for load in loaders]
        evaluate = ["evaluate", "--checkpoint", path, "--data", pendulum_store]
        bad.append(_expect_cli_error(capsys, evaluate, pattern))
        bad = [b for b in bad if b]
        if (path.read_bytes() if path.is_file() else None) != before:
            bad.append("the file changed")
        clear += not bad
        problems += [f"{name}: {b}" for b in bad]
    print(f"\nbad checkpoints tried {len(cases)}, clear errors {clear}")
    assert not problems, "\n".join(problems)
    assert load_checkpoint(checkpoints["transformer"])["format"] == CHECKPOINT_FORMAT


if __name__ == "__main__" and sys.argv[1:] == ["--driver"]:
    _driver()


@linux_only
def test_a_save_killed_mid_write_leaves_the_old_checkpoint_and_the_next_save_cleans_up(tmp_path):
    model = MLPDynamics(3, 1, hidden=8, layers=1)
    path = tmp_path / "last.pt"
    model.save(path, step=1)
    before = path.read_bytes()
    pid = os.fork()
    if pid == 0:

        def half_then_die(obj: Any, f: Any) -> None:
            f.write(b"PK\x03\x04 half a checkpoint")
            f.flush()
            os.kill(os.getpid(), signal.SIGKILL)

        torch.save = half_then_die
        try:
            model.save(path, step=2)
        finally:
            os._exit(1)  # not reached: the kill comes first
    _, status = os.waitpid(pid, 0)
    assert os.waitstatus_to_exitcode(status) == -signal.SIGKILL
    left = sorted(p.name for p in tmp_path.iterdir())
    assert left[0].startswith(f".last.pt.{pid}.") and left[1:] == ["last.pt"]
    assert path.read_bytes() == before  # the old checkpoint, whole
    assert DynamicsModel.load(path).checkpoint_extra["step"] == 1
    model.save(path, step=3)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["last.pt"]
    assert DynamicsModel.load(path).checkpoint_extra["step"] == 3
