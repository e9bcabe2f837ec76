"""Replaying a clip from the command line: ``iik targets CLIP.bvh --model ID`` writes the clip's
limb-space targets, and ``iik solve --stdin --track NAME`` answers them as one track, each
frame from the last answer, as the stream's tracked frames are answered."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from iik_core.bvh import read_bvh
from iik_core.model_file import load_model
from iik_core.solver import Solver

PROJECT = Path(__file__).resolve().parents[1]
SHIPPED = PROJECT / "models"
LEG = "cmu/right_leg"


def iik(*args, stdin: str | None = None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "iik_core.cli", *map(str, args)], input=stdin, capture_output=True,
                          text=True, timeout=300)


@pytest.fixture(scope="module")
def clip(mocap_file):
    return mocap_file("cmu", "131_03.bvh")


@pytest.fixture(scope="module")
def targets(clip) -> list[list[float]]:
    done = iik("targets", clip, "--model", LEG, "--models-dir", SHIPPED)
    assert done.returncode == 0, done.stderr
    return [json.loads(line) for line in done.stdout.splitlines()]


def test_targets_are_one_line_per_frame_and_reachable(clip, targets):
    assert len(targets) == read_bvh(clip).n_frames
    solver = Solver(load_model(SHIPPED / "cmu" / "right_leg.iikm"))
    reachable = [solver.lookup(t)[2] for t in targets]
    assert np.mean(reachable) > 0.95  # the limb's own motion lies in its reach


def test_solve_track_answers_each_frame_from_the_last_answer(targets):
    lines = "".join(json.dumps(t) + "\n" for t in targets[:20])
    done = iik("solve", LEG, "--stdin", "--track", "clip", "--models-dir", SHIPPED, stdin=lines)
    assert done.returncode == 0, done.stderr
    answers = [json.loads(line) for line in done.stdout.splitlines()]
    assert len(answers) == 20 and answers[0]["tracked"] is False and all(a["tracked"] for a in answers[1:])
    solver = Solver(load_model(SHIPPED / "cmu" / "right_leg.iikm"))
    previous = None
    for i, (target, answer) in enumerate(zip(targets[:20], answers)):
        expected = solver.solve(target, True, previous=previous)
        np.testing.assert_allclose(answer["dofs"], expected.dofs, rtol=1e-9, atol=1e-9, err_msg=f"frame {i}")
        previous = expected.dofs


def test_a_bad_line_leaves_the_track_as_it_was(targets):
    lines = json.dumps(targets[0]) + "\n[1, 2]\n" + json.dumps(targets[1]) + "\n"
    done = iik("solve", LEG, "--stdin", "--track", "clip", "--models-dir", SHIPPED, stdin=lines)
    first, bad, second = (json.loads(line) for line in done.stdout.splitlines())
    assert done.returncode == 1 and "error" in bad and second["tracked"] is True
    solver = Solver(load_model(SHIPPED / "cmu" / "right_leg.iikm"))
    expected = solver.solve(targets[1], True, previous=np.array(first["dofs"]))
    np.testing.assert_allclose(second["dofs"], expected.dofs, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("args, words", [
    (["1", "2", "3", "--track", "t"], "give --stdin too"),
    (["--stdin", "--track", "bad name!"], "track name"),
])
def test_track_mistakes_are_one_line(args, words):
    done = iik("solve", LEG, *args, "--models-dir", SHIPPED, stdin="")
    assert done.returncode != 0 and words in done.stderr and "Traceback" not in done.stderr, done.stderr
