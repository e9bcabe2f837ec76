"""The clients' standalone examples, run as their documentation says, against the tests' server:
the Godot project in clients/godot (example/follow_foot.gd) and the C# console program
(clients/csharp/Example), built with the very mcs commands the docs give."""
from __future__ import annotations

import re
import shlex
import shutil
import subprocess

from support import PROJECT, require_tool, run_godot

GODOT_COMMAND = "godot3-server --no-window --path clients/godot -s res://example/follow_foot.gd"
DOCS = [PROJECT / "docs" / "engines.md", PROJECT / "clients" / "csharp" / "README.md", PROJECT / "clients" / "godot" / "README.md"]
FRAME = re.compile(r"frame (\d+): toe (\d+\.\d+) m from the target, knee at \(.*\), tracked: (True|False)")


def documented_commands(program: str) -> list[str]:
    """Every ``program ...`` command in the docs: inline code, or a line of a fenced block."""
    found = []
    for path in DOCS:
        text = path.read_text()
        found += re.findall(rf"`({program} [^`\n]+)`", text)
        for block in re.findall(r"```(?:sh|bash)?\n(.*?)```", text, flags=re.S):
            found += [line.split(" #")[0].strip() for line in block.splitlines() if line.startswith(program + " ")]
    return list(dict.fromkeys(found))


def check_frames(stdout: str) -> None:
    frames = [FRAME.search(line) for line in stdout.splitlines()]
    frames = [m for m in frames if m]
    assert [int(m[1]) for m in frames] == list(range(12)), stdout[-3000:]
    assert [m[3] for m in frames] == ["False"] + ["True"] * 11  # a track: answers follow from the one before
    assert all(float(m[2]) < 0.001 for m in frames), stdout  # the foot reaches each target (metres)


def test_godot_example_runs_as_documented(server, tmp_path):
    for path in (PROJECT / "docs" / "engines.md", PROJECT / "clients" / "godot" / "README.md"):
        assert GODOT_COMMAND in path.read_text(), f"{path.name} does not give `{GODOT_COMMAND}`"
    project = tmp_path / "godot"
    shutil.copytree(PROJECT / "clients" / "godot", project)
    home = tmp_path / "home"  # where Godot keeps its settings, apart from the project
    run = run_godot(project, "res://example/follow_foot.gd", {"IIK_URL": server.url, "HOME": str(home)})
    check_frames(run.stdout)
    assert "follow_foot: done" in run.stdout
    assert sorted(p.name for p in project.iterdir()) == sorted(p.name for p in (PROJECT / "clients" / "godot").iterdir()), \
        "running the example wrote into the project folder"


def test_csharp_builds_and_the_example_runs_as_documented(server, tmp_path):
    require_tool("mcs")
    mono = require_tool("mono")
    commands = documented_commands("mcs")
    assert "mcs -r:System.Net.Http.dll -target:library -out:Iik.dll *.cs" in commands, commands
    assert "mcs -r:System.Net.Http.dll -r:Iik.dll -out:Example.exe Example/Example.cs" in commands, commands
    folder = tmp_path / "csharp"
    shutil.copytree(PROJECT / "clients" / "csharp", folder)
    for command in commands:  # as a reader types them, in clients/csharp (the shell expands *.cs)
        build = subprocess.run(command, shell=True, cwd=folder, capture_output=True, text=True, timeout=300)
        assert build.returncode == 0, f"{command}\n{build.stdout}{build.stderr}"
    [run_line] = [c for c in documented_commands("mono") if "Example.exe" in c]
    argv = [mono if word == "mono" else word for word in shlex.split(run_line)]
    argv = [server.url if word.startswith("http://") else word for word in argv]
    run = subprocess.run(argv, cwd=folder, capture_output=True, text=True, timeout=300)
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-3000:]
    check_frames(run.stdout)
    assert "Example: done" in run.stdout


def test_the_csharp_example_says_what_failed(tmp_path):
    """Against no server the example exits 1 with one line naming the problem."""
    mcs, mono = require_tool("mcs"), require_tool("mono")
    exe = tmp_path / "Example.exe"
    sources = sorted((PROJECT / "clients" / "csharp").glob("*.cs"))
    build = subprocess.run([mcs, "-r:System.Net.Http.dll", "-out:" + str(exe), *map(str, sources),
                            str(PROJECT / "clients" / "csharp" / "Example" / "Example.cs")],
                           capture_output=True, text=True, timeout=300)
    assert build.returncode == 0, build.stdout + build.stderr
    run = subprocess.run([mono, str(exe), "http://127.0.0.1:9"], capture_output=True, text=True, timeout=300)
    assert run.returncode == 1 and "connection_error" in run.stderr and "127.0.0.1:9" in run.stderr, run.stderr
    assert "   at " not in run.stderr  # no stack trace
