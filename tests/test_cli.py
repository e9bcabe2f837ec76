"""The ``iik`` command, run as a separate process: train, models, solve (single, refine, candidates, stdin), errors.

Commands run as ``python -m iik_core.cli`` with the interpreter running the tests, which works
wherever the package is importable (a fresh CI venv included); one test checks the installed
``iik`` console script itself.
"""
from __future__ import annotations

import io
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from iik_core.model import load_training_data, train_model
from iik_core.model_file import encode_model, load_model
from iik_core.solver import Solver

CHAIN = "RightHip,RightKnee,RightAnkle"
TIMEOUT = 300
# Sub-commands contributed by other packages announce on stderr when they cannot load; that notice is
# not part of a command's own output.
PLUGIN_NOTICE = re.compile(r"^iik: command '[^']*' is unavailable \(.*\)$")


def command(*args) -> list[str]:
    return [sys.executable, "-m", "iik_core.cli", *[str(a) for a in args]]


def clean_env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "IIK_MODELS_DIR"}
    env.update(extra)
    return env


def run(*args, stdin: str | None = None, cwd=None, env=None) -> subprocess.CompletedProcess:
    return subprocess.run(command(*args), input=stdin, capture_output=True, text=True, cwd=cwd,
                          env=env or clean_env(), timeout=TIMEOUT)


def run_all(jobs: dict, cwd) -> dict:
    """Start every job at once (they are independent), then collect them."""
    procs = {
        name: subprocess.Popen(command(*args), stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                               text=True, cwd=cwd, env=clean_env())
        for name, (args, _) in jobs.items()
    }
    out = {}
    for name, proc in procs.items():
        stdout, stderr = proc.communicate(jobs[name][1], timeout=TIMEOUT)
        out[name] = subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr)
    return out


def err_lines(proc) -> list[str]:
    return [line for line in proc.stderr.splitlines() if line.strip() and not PLUGIN_NOTICE.match(line)]


class CLI:
    def __init__(self, root: Path, models: Path, train: subprocess.CompletedProcess, clip: Path):
        self.root, self.models, self.train, self.clip = root, models, train, clip

    @property
    def model_file(self) -> Path:
        return self.models / "cmu" / "right_leg.iikm"


@pytest.fixture(scope="module")
def cli(tmp_path_factory, mocap_file) -> CLI:
    """``iik train`` on 131_01 into a fresh models directory named ``models``."""
    root = tmp_path_factory.mktemp("cli")
    models = root / "models"
    clip = mocap_file("cmu", "131_01.bvh")
    train = run("train", clip, "--skeleton", "cmu", "--limb", "right_leg", "--chain", CHAIN,
                "--end-effector", "RightToe", "--models-dir", models, cwd=root)
    return CLI(root, models, train, clip)


@pytest.fixture(scope="module")
def model(cli):
    assert cli.train.returncode == 0, cli.train.stderr
    return load_model(cli.model_file)


@pytest.fixture(scope="module")
def solver(model):
    return Solver(model)


@pytest.fixture(scope="module")
def targets(heldout):
    return heldout.targets[[3, 40, 77]]


def solve_args(cli, target, *extra):
    return ["solve", "cmu/right_leg", *[repr(float(v)) for v in target], *extra, "--models-dir", cli.models]


# --- train and models ---------------------------------------------------------------------


def test_train_prints_the_summary_and_writes_the_model(cli, model):
    proc = cli.train
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr
    # Off a terminal, no bar; plain progress lines come only for a training of over 5 s.
    assert err_lines(proc) == []
    declared_frames = int(re.search(r"Frames:\s*(\d+)", cli.clip.read_text()).group(1))
    summary = proc.stdout.strip()
    assert len(summary.splitlines()) == 1
    assert re.search(rf"\b{declared_frames} frames\b", summary), summary
    assert re.search(rf"\b{model.posture_map.n_neurons} neurons\b", summary), summary
    assert re.search(r"\b\d+(\.\d+)? ?s\b", summary), summary
    assert "cmu/right_leg" in summary
    assert cli.model_file.is_file()
    assert sorted(os.listdir(cli.model_file.parent)) == ["right_leg.iikm"]
    assert model.model_id == "cmu/right_leg" and model.limb.dof == 9
    assert [c.name for c in model.clips] == ["131_01.bvh"] and model.clips[0].frames == declared_frames


def test_train_in_another_process_gives_the_same_bytes(cli, model):
    data = load_training_data([cli.clip], CHAIN.split(","), "RightToe")
    here = train_model("cmu", "right_leg", data, progress=False)
    assert cli.model_file.read_bytes() == encode_model(here)


def models_rows(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith("cmu/right_leg")]


def test_models_lists_the_trained_model(cli, model):
    proc = run("models", cwd=cli.root)  # no --models-dir, no IIK_MODELS_DIR: ./models
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr and err_lines(proc) == []
    rows = models_rows(proc.stdout)
    assert len(rows) == 1, proc.stdout
    assert re.search(rf"\b9\b.*\b{model.posture_map.n_neurons}\b", rows[0])
    assert "RightHip" in rows[0] and "RightToe" in rows[0]


def in_process(argv, capsys, stdin: str | None = None, monkeypatch=None):
    """``iik ARGV`` in this process: (exit code, stdout, stderr lines without plugin notices)."""
    from iik_core import cli as iik_cli

    if stdin is not None:
        monkeypatch.setattr(sys, "stdin", io.StringIO(stdin))
    code = iik_cli.main([str(a) for a in argv])
    captured = capsys.readouterr()
    lines = [line for line in captured.err.splitlines() if line.strip() and not PLUGIN_NOTICE.match(line)]
    return code, captured.out, lines


def test_models_json_environment_and_empty_directory(cli, model, capsys, monkeypatch):
    code, out, err = in_process(["models", "--json", "--models-dir", cli.models], capsys)
    assert code == 0 and err == []
    listing = json.loads(out)
    assert [m["id"] for m in listing["models"]] == ["cmu/right_leg"]
    entry = listing["models"][0]
    assert entry["dof"] == 9 and entry["neurons"] == model.posture_map.n_neurons
    assert entry["joints"] == CHAIN.split(",")
    assert entry["limb_length"] == pytest.approx(model.limb.limb_length)
    # IIK_MODELS_DIR is the default directory ...
    monkeypatch.chdir(cli.root.parent)
    monkeypatch.setenv("IIK_MODELS_DIR", str(cli.models))
    code, out, err = in_process(["models"], capsys)
    assert code == 0 and len(models_rows(out)) == 1
    # ... and --models-dir wins over it.
    (cli.root / "nothing-here").mkdir()
    code, out, err = in_process(["models", "--models-dir", cli.root / "nothing-here"], capsys)
    assert code == 0 and models_rows(out) == []
    # A broken file is skipped with a note, the others are still listed.
    other = cli.root / "mixed"
    (other / "cmu").mkdir(parents=True)
    shutil.copy(cli.model_file, other / "cmu" / "right_leg.iikm")
    (other / "cmu" / "left_leg.iikm").write_bytes(b"garbage")
    code, out, err = in_process(["models", "--models-dir", other], capsys)
    assert code == 0 and len(models_rows(out)) == 1
    assert len(err) == 1 and "left_leg.iikm" in err[0]


def test_console_script_is_installed(cli, model):
    here = Path(sys.executable).parent
    names = ["iik.exe", "iik"] if os.name == "nt" else ["iik"]
    script = next((str(here / n) for n in names if (here / n).is_file()), None) or shutil.which("iik")
    if script is None:
        pytest.fail(f"the 'iik' console script is not installed (looked beside {sys.executable} and on PATH)")
    proc = subprocess.run([script, "models", "--models-dir", str(cli.models)], capture_output=True, text=True,
                          env=clean_env(), timeout=TIMEOUT)
    assert proc.returncode == 0, proc.stderr
    assert "cmu/right_leg" in proc.stdout


# --- solve --------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def answers(cli, model, targets):
    """Every successful solve invocation, run concurrently."""
    t = targets
    stdin_ok = "".join(json.dumps(list(map(float, x))) + "\n" for x in t)
    stdin_bad = (json.dumps(list(map(float, t[0]))) + "\n" + "[1, 2]\n" + json.dumps(list(map(float, t[1]))) + "\n"
                 + "not json at all\n" + "[NaN, 0, 0]\n" + json.dumps(list(map(float, t[2]))) + "\n")
    jobs = {
        "single": (solve_args(cli, t[0]), None),
        "refine": (solve_args(cli, t[1], "--refine"), None),
        "candidates": (solve_args(cli, t[2], "--candidates", "3"), None),
        "stdin": (["solve", "cmu/right_leg", "--stdin", "--models-dir", cli.models], stdin_ok),
        "stdin-bad": (["solve", "cmu/right_leg", "--stdin", "--models-dir", cli.models], stdin_bad),
    }
    return run_all(jobs, cwd=cli.root)


def one_document(proc):
    assert proc.returncode == 0, proc.stderr
    assert "Traceback" not in proc.stderr and err_lines(proc) == []
    lines = proc.stdout.strip().splitlines()
    assert len(lines) == 1, proc.stdout
    return json.loads(lines[0])


def test_solve_prints_one_solution(answers, model, solver, targets, check_solution):
    doc = one_document(answers["single"])
    check_solution(doc, model.limb.joint_names, model.limb.channels, targets[0])
    expected = solver.solve(targets[0])
    assert doc["neuron"] == expected.neuron
    assert doc["refined"] is False and doc["iterations"] == 0
    assert doc["dofs"] == expected.dofs.tolist()  # full precision: JSON numbers round-trip exactly
    assert doc["positions"] == expected.positions.tolist()
    assert doc["reachable"] is True


def test_solve_refine_reaches_the_tolerance(answers, model, targets, check_solution):
    doc = one_document(answers["refine"])
    check_solution(doc, model.limb.joint_names, model.limb.channels, targets[1])
    assert doc["refined"] is True and doc["reachable"] is True
    assert doc["error"] <= 1e-4 * model.limb.limb_length
    assert np.linalg.norm(np.array(doc["end_effector"]) - targets[1]) <= 1e-4 * model.limb.limb_length
    assert model.limits.contains(model.space, model.space.from_channels(np.array(doc["dofs"]))).all()


def test_solve_candidates(answers, model, solver, targets, check_solution):
    doc = one_document(answers["candidates"])
    assert set(doc) == {"candidates"}
    found = doc["candidates"]
    assert 1 <= len(found) <= 3
    for c in found:
        check_solution(c, model.limb.joint_names, model.limb.channels, targets[2])
    assert [c["error"] for c in found] == sorted(c["error"] for c in found)
    assert found[0]["neuron"] == solver.solve(targets[2]).neuron
    assert [c["neuron"] for c in found] == [s.neuron for s in solver.candidates(targets[2], 3)]


def check_stdin_answers(lines, model, solver, targets, check_solution, refine):
    docs = [json.loads(line) for line in lines]
    assert len(docs) == 3
    for doc, target in zip(docs, targets):
        check_solution(doc, model.limb.joint_names, model.limb.channels, target)
        expected = solver.solve(target, refine=refine)
        assert doc["neuron"] == expected.neuron
        assert doc["dofs"] == expected.dofs.tolist()
        assert doc["refined"] is refine
        if refine:
            assert doc["error"] <= 1e-4 * model.limb.limb_length


def test_solve_stdin_answers_each_line_in_order(answers, model, solver, targets, check_solution):
    proc = answers["stdin"]
    assert proc.returncode == 0, proc.stderr
    assert err_lines(proc) == []
    check_stdin_answers(proc.stdout.splitlines(), model, solver, targets, check_solution, refine=False)


def test_solve_stdin_with_refine(cli, model, solver, targets, check_solution, capsys, monkeypatch):
    lines = "\n".join(json.dumps(list(map(float, t))) for t in targets) + "\n"
    code, out, err = in_process(["solve", "cmu/right_leg", "--stdin", "--refine", "--models-dir", cli.models], capsys,
                                stdin=lines, monkeypatch=monkeypatch)
    assert code == 0 and err == []
    check_stdin_answers(out.splitlines(), model, solver, targets, check_solution, refine=True)


def test_solve_stdin_bad_lines_get_error_objects_and_the_rest_answers(answers, model, solver, targets, check_solution):
    proc = answers["stdin-bad"]
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    docs = [json.loads(line) for line in proc.stdout.splitlines()]
    assert len(docs) == 6
    for index in (1, 3, 4):  # [1, 2], not JSON, NaN
        assert set(docs[index]) == {"error"}, docs[index]
        assert isinstance(docs[index]["error"], dict) and docs[index]["error"].get("message")
    for index, target in ((0, targets[0]), (2, targets[1]), (5, targets[2])):
        check_solution(docs[index], model.limb.joint_names, model.limb.channels, target)
        assert docs[index]["neuron"] == solver.solve(target).neuron
    problems = err_lines(proc)
    assert any("line 2" in p for p in problems) and any("line 4" in p for p in problems)
    assert any("line 5" in p for p in problems)


# --- errors: one line on stderr, non-zero exit, no traceback ---------------------------------


TRUNCATED_BVH = """HIERARCHY
ROOT Hips
{
  OFFSET 0 0 0
  CHANNELS 3 Zrotation Yrotation Xrotation
  JOINT Knee
  {
    OFFSET 0 -1 0
    CHANNELS 1 Xrotation
    End Site
    {
      OFFSET 0 -1 0
    }
  }
}
MOTION
Frames: 3
Frame Time: 0.1
1 2 3 4
5 6 7 8
"""


@pytest.fixture(scope="module")
def failures(cli, model, targets):
    broken_dir = cli.root / "broken"
    (broken_dir / "cmu").mkdir(parents=True)
    broken = broken_dir / "cmu" / "right_leg.iikm"
    raw = bytearray(cli.model_file.read_bytes())
    raw[len(raw) // 2] ^= 0x10
    broken.write_bytes(bytes(raw))
    bad_bvh = cli.root / "truncated.bvh"
    bad_bvh.write_text(TRUNCATED_BVH)
    bad_ranges = cli.root / "ranges.json"
    bad_ranges.write_text('{"joints": {"RightKnee": {"Xrotation": [150, 0]}}}')
    train = ["train", cli.clip, "--skeleton", "cmu", "--limb", "right_leg", "--end-effector", "RightToe",
             "--models-dir", cli.root / "scratch"]
    target = [repr(float(v)) for v in targets[0]]
    jobs = {
        "unknown-model": (["solve", "cmu/left_tentacle", *target, "--models-dir", cli.models], ["cmu/left_tentacle"]),
        "unknown-joint": (train + ["--chain", "RightHip,RightKnie,RightAnkle"], ["RightKnie", str(cli.clip)]),
        "malformed-bvh": (["train", bad_bvh, "--skeleton", "t", "--limb", "leg", "--chain", "Hips,Knee",
                           "--end-effector", "end-site", "--models-dir", cli.root / "scratch"], [str(bad_bvh)]),
        "corrupted-model": (["solve", "cmu/right_leg", *target, "--models-dir", broken_dir], [str(broken), "checksum"]),
    }
    results = run_all({name: (args, None) for name, (args, _) in jobs.items()}, cwd=cli.root)
    in_process_jobs = {
        "bad-model-id": (["solve", "CMU/Right Leg", *target, "--models-dir", cli.models], ["CMU/Right Leg"]),
        "unknown-end-effector": (["train", cli.clip, "--skeleton", "cmu", "--limb", "right_leg", "--chain", CHAIN,
                                  "--end-effector", "RightToes", "--models-dir", cli.root / "scratch"], ["RightToes"]),
        "missing-bvh": (["train", cli.root / "absent.bvh", "--skeleton", "t", "--limb", "leg", "--chain", "Hips",
                         "--end-effector", "Knee", "--models-dir", cli.root / "scratch"], ["absent.bvh"]),
        "bad-ranges": (train + ["--chain", CHAIN, "--dof-ranges", bad_ranges], [str(bad_ranges)]),
        "two-coordinates": (["solve", "cmu/right_leg", "1", "2", "--models-dir", cli.models], ["3"]),
        "candidates-zero": (["solve", "cmu/right_leg", *target, "--candidates", "0", "--models-dir", cli.models], []),
        "stdin-and-target": (["solve", "cmu/right_leg", *target, "--stdin", "--models-dir", cli.models], ["stdin"]),
    }
    out = {name: (results[name], words) for name, (_, words) in jobs.items()}
    return out, in_process_jobs


SUBPROCESS_FAILURES = ["unknown-model", "unknown-joint", "malformed-bvh", "corrupted-model"]
IN_PROCESS_FAILURES = ["bad-model-id", "unknown-end-effector", "missing-bvh", "bad-ranges", "two-coordinates",
                       "candidates-zero", "stdin-and-target"]


@pytest.mark.parametrize("name", SUBPROCESS_FAILURES)
def test_errors_are_one_line_without_traceback(failures, name):
    proc, words = failures[0][name]
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    lines = err_lines(proc)
    assert len(lines) == 1, proc.stderr
    for word in words:
        assert word in lines[0], (word, lines[0])
    assert proc.stdout.strip() == ""


@pytest.mark.parametrize("name", IN_PROCESS_FAILURES)
def test_more_errors_are_one_line(failures, name, capsys):
    argv, words = failures[1][name]
    code, out, err = in_process(argv, capsys)  # an exception escaping main() would fail the test
    assert code != 0
    assert len(err) == 1, err
    for word in words:
        assert word in err[0], (word, err[0])
    assert out.strip() == ""


def test_failed_training_writes_no_model(failures, cli):
    scratch = cli.root / "scratch"
    assert not scratch.exists() or not any(scratch.rglob("*.iikm"))
