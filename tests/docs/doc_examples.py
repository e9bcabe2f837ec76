"""The command examples of README.md and docs/*.md, run against the shipped models, their shown
figures compared with what the commands print, and rewritten from it when the models change.

An example is a command line in a ```` ```sh ```` block (``\\`` continuations joined) followed
by ``# `` lines: the output, as the docs sketch it (``...`` where they leave things out). The
commands run here are the quick ones whose answer the shipped models decide:

- ``curl ... localhost:8000/...``: run as written (with bash and curl) against an ``iik serve``
  of the shipped models started for the purpose, its address put in place of ``localhost:8000``;
- ``.venv/bin/iik solve|models|targets ...`` (also at the end of a pipe): run as written from the
  project's root, with ``IIK_MODELS_DIR`` unset so that they read the shipped models.

Python blocks (```` ```python ````) that name ``http://127.0.0.1:8000`` are run too, as scripts (an ``async
def`` they define is called), and must run without an error.

Other commands (training, serving, evaluation, containers, the fleet, benches) take minutes or
change things; their outputs are not figures of the shipped models and are not run here.

The *figures* of an output sketch are its ``"key": value`` pairs (numbers, booleans, null,
strings; a string with ``...`` stands for its start) and, for a table such as ``iik models``
prints, each row's numbers, the row found by its first word. A figure matches when the
printed value, rounded to the digits the docs show, equals it (1 % slack for the rounding of
the last digit).

Regenerate every figure after the models change (from the project's root)::

    .venv/bin/python tests/docs/doc_examples.py --write

which starts its own server, runs every example and rewrites the figures in place, keeping the
docs' digits and layout; without ``--write`` it lists the examples whose figures differ.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import shlex
import socket
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

PROJECT = Path(__file__).resolve().parents[2]
DOCS = [PROJECT / "README.md", *sorted((PROJECT / "docs").glob("*.md"))]
SHOWN_HOST = "localhost:8000"
RUNNABLE = re.compile(r"(^|\|\s*)(curl\s.*localhost:8000|\.venv/bin/iik (solve|models|targets)\b)")
PAIR = re.compile(r'"(?P<key>[A-Za-z_][A-Za-z0-9_]*)"\s*:\s*(?P<value>-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?|true|false|null'
                  r'|"(?:[^"\\]|\\.)*")')
NUMBER = re.compile(r"-?\d+(?:\.\d+)?(?:[eE][-+]?\d+)?")
SLACK = 0.01


@dataclass
class Example:
    doc: Path
    line: int  # 1-based line of the command's first line
    command: str
    sketch_lines: list[int] = field(default_factory=list)  # 0-based indices of its "# " lines in the doc

    @property
    def where(self) -> str:
        return f"{self.doc.relative_to(PROJECT)}:{self.line}"


def examples_of(doc: Path) -> list[Example]:
    lines = doc.read_text().splitlines()
    found, in_sh, i = [], False, 0
    while i < len(lines):
        text = lines[i]
        if text.startswith("```"):
            in_sh = not in_sh and text.strip() in ("```sh", "```bash", "```console")
            i += 1
            continue
        if not in_sh or not text.strip() or text.lstrip().startswith("#"):
            i += 1
            continue
        start, command = i, text.rstrip()
        while command.endswith("\\") and i + 1 < len(lines):
            i += 1
            command = command[:-1].rstrip() + " " + lines[i].strip()
        command = re.sub(r"\s+#\s.*$", "", command)  # a comment after the command
        example = Example(doc, start + 1, command)
        i += 1
        while i < len(lines) and lines[i].startswith("#"):
            example.sketch_lines.append(i)
            i += 1
        # A command on a models folder of its own depends on a training example run before it.
        if RUNNABLE.search(command) and "--models-dir" not in command:
            found.append(example)
    return found


def all_examples() -> list[Example]:
    return [e for doc in DOCS for e in examples_of(doc)]


SHOWN_URL = "http://127.0.0.1:8000"


@dataclass
class Program:
    """A ```` ```python ```` block that talks to a server (names ``http://127.0.0.1:8000``)."""
    doc: Path
    line: int
    source: str

    @property
    def where(self) -> str:
        return f"{self.doc.relative_to(PROJECT)}:{self.line}"


def programs() -> list[Program]:
    found = []
    for doc in DOCS:
        lines = doc.read_text().splitlines()
        start = None
        for i, text in enumerate(lines):
            if start is None and text.strip() == "```python":
                start = i + 1
            elif start is not None and text.startswith("```"):
                source = "\n".join(lines[start:i]) + "\n"
                if SHOWN_URL in source:
                    found.append(Program(doc, start, source))
                start = None
    return found


def run_program(program: Program, server_url: str) -> str:
    """The block run as a script from the project's root (``service`` importable, as in a checkout),
    the server's address in place of the one shown; an ``async def`` it defines is run too."""
    source = program.source.replace(SHOWN_URL, server_url)
    called = re.findall(r"^async def (\w+)\(\):", source, flags=re.M)
    if called:
        source += "\nimport asyncio\n" + "".join(f"asyncio.run({name}())\n" for name in called)
    env = {k: v for k, v in os.environ.items() if k != "IIK_MODELS_DIR"}
    done = subprocess.run([sys.executable, "-c", source], cwd=PROJECT, capture_output=True, text=True, timeout=300,
                          env=env)
    if done.returncode != 0:
        raise AssertionError(f"{program.where}: the example fails:\n{done.stderr[-2000:]}")
    return done.stdout


# --- running -----------------------------------------------------------------------------------

# The environment the docs' commands name (.venv/bin/...) is the one running this: under CI it
# has another name (.ci-venv), so the commands run with this interpreter's own bin directory.
BIN = Path(sys.executable).parent


def run(example: Example, server_url: str) -> str:
    command = example.command.replace(SHOWN_HOST, server_url.split("://", 1)[1]).replace(".venv/bin/", f"{BIN}/")
    env = {k: v for k, v in os.environ.items() if k != "IIK_MODELS_DIR"}
    done = subprocess.run(["bash", "-o", "pipefail", "-c", command], cwd=PROJECT, capture_output=True, text=True,
                          timeout=300, env=env)
    if done.returncode != 0:
        raise AssertionError(f"{example.where}: `{example.command}` failed ({done.returncode}):\n{done.stderr[-2000:]}")
    return done.stdout


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def start_server(log: Path) -> tuple[subprocess.Popen, str]:
    """``iik serve`` of the shipped models, once every entry point is warm."""
    import httpx

    port = _free_port()
    env = {k: v for k, v in os.environ.items() if k != "IIK_MODELS_DIR"}
    with log.open("wb") as out:
        process = subprocess.Popen([str(BIN / "iik"), "serve", "--models-dir",
                                    str(PROJECT / "models"), "--port", str(port)],
                                   stdout=out, stderr=subprocess.STDOUT, env=env)
    url = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 900
    while time.monotonic() < deadline:
        if process.poll() is not None:
            raise RuntimeError(f"iik serve exited:\n{log.read_text()[-3000:]}")
        try:
            ready = httpx.get(url + "/readyz", timeout=2)
            if ready.status_code == 200 and "warming" not in ready.json():
                return process, url
        except httpx.TransportError:
            pass
        time.sleep(0.3)
    process.kill()
    raise RuntimeError(f"iik serve was not ready:\n{log.read_text()[-3000:]}")


# --- figures -------------------------------------------------------------------------------------

def _walk(value):
    """Every (key, value) of a JSON document, depth first, in order."""
    if isinstance(value, dict):
        for key, item in value.items():
            yield key, item
            yield from _walk(item)
    elif isinstance(value, list):
        for item in value:
            yield from _walk(item)


def _documents(output: str) -> list:
    docs = []
    for line in output.splitlines():
        line = line.strip()
        if line.startswith(("{", "[")):
            try:
                docs.append(json.loads(line))
            except json.JSONDecodeError:
                pass
    if not docs and output.strip().startswith(("{", "[")):
        try:
            docs.append(json.loads(output))
        except json.JSONDecodeError:
            pass
    return docs


def _shown_digits(text: str) -> int:
    return len(text.split(".", 1)[1].split("e")[0].split("E")[0]) if "." in text else 0


def _matches(shown: str, actual) -> bool:
    if shown in ("true", "false", "null"):
        return json.dumps(actual) == shown
    if shown.startswith('"'):
        text = json.loads(shown)
        if not isinstance(actual, str):
            return False
        return actual.startswith(text.split("...", 1)[0]) if "..." in text else actual == text
    if isinstance(actual, bool) or not isinstance(actual, (int, float)):
        return False
    value = float(shown)
    if "." not in shown and "e" not in shown.lower():
        return float(actual) == value
    step = 10.0 ** -_shown_digits(shown)
    return abs(round(float(actual), _shown_digits(shown)) - value) <= step * 0.5 + SLACK * abs(value)


def _formatted(shown: str, actual) -> str:
    """``actual`` written as the docs wrote ``shown`` (its digits)."""
    if shown.startswith('"') or shown in ("true", "false", "null"):
        if isinstance(actual, str) and len(actual) > 80:
            return json.dumps(actual[:40] + "...")  # a long string is shown by its start
        return json.dumps(actual)
    if "." not in shown:
        return str(int(round(float(actual))))
    return f"{float(actual):.{_shown_digits(shown)}f}"


@dataclass
class Figure:
    line: int  # 0-based line in the doc
    span: tuple[int, int]  # of the value within the line
    shown: str
    actual: object
    what: str

    @property
    def ok(self) -> bool:
        return self.actual is not _MISSING and _matches(self.shown, self.actual)


_MISSING = object()


def figures(example: Example, output: str) -> list[Figure]:
    lines = example.doc.read_text().splitlines()
    docs = _documents(output)
    out: list[Figure] = []
    if docs:
        pairs = [(k, v) for doc in docs for k, v in _walk(doc)]
        used: dict[str, int] = {}
        for index in example.sketch_lines:
            for m in PAIR.finditer(lines[index]):
                key = m.group("key")
                seen = [v for k, v in pairs if k == key]
                n = used.get(key, 0)
                used[key] = n + 1
                actual = seen[n] if n < len(seen) else _MISSING
                if isinstance(actual, (dict, list)):
                    continue  # a sketch never spells out a whole object
                out.append(Figure(index, m.span("value"), m.group("value"), actual, f'"{key}"'))
        return out
    rows = {line.split()[0]: line.split() for line in output.splitlines() if line.split()}
    for index in example.sketch_lines:
        words = lines[index][1:].split()
        if not words or words[0] not in rows or words[0] == "...":
            continue
        actual_words = [w for w in rows[words[0]] if NUMBER.fullmatch(w)]
        offset = lines[index].index(words[0]) + len(words[0])
        for k, m in enumerate(NUMBER.finditer(lines[index], offset)):
            if not re.fullmatch(NUMBER, m.group()) or (m.start() > 0 and lines[index][m.start() - 1] not in " \t"):
                continue
            actual = float(actual_words[k]) if k < len(actual_words) else _MISSING
            out.append(Figure(index, m.span(), m.group(), actual, f"{words[0]} column {k + 1}"))
    return out


def rewrite(doc: Path, found: list[Figure]) -> int:
    """The figures that differ, rewritten in ``doc`` (right to left within a line: spans stay valid)."""
    lines = doc.read_text().splitlines(keepends=True)
    changed = 0
    for figure in sorted(found, key=lambda f: (f.line, -f.span[0])):
        if figure.ok or figure.actual is _MISSING:
            continue
        text = lines[figure.line]
        new = _formatted(figure.shown, figure.actual)
        start, end = figure.span
        if not figure.shown.startswith('"') and '"' not in text[max(0, start - 2):start]:
            new = new.rjust(end - start)  # a table's column keeps its width
        lines[figure.line] = text[:start] + new + text[end:]
        changed += 1
    doc.write_text("".join(lines))
    return changed


def main() -> int:
    parser = argparse.ArgumentParser(description="Run the docs' command examples; --write rewrites their figures")
    parser.add_argument("--write", action="store_true", help="rewrite every figure that differs, in place")
    parser.add_argument("--url", default=None, help="a running server of the shipped models (default: start one)")
    args = parser.parse_args()
    process = None
    url = args.url
    if url is None:
        log = Path(os.environ.get("TMPDIR", "/tmp")) / "doc-examples-serve.log"
        process, url = start_server(log)
    differing = 0
    try:
        by_doc: dict[Path, list[Figure]] = {}
        for example in all_examples():
            found = figures(example, run(example, url))
            bad = [f for f in found if not f.ok]
            differing += len(bad)
            for f in bad:
                print(f"{example.where}: {f.what} shown {f.shown}, printed {f.actual!r}")
            by_doc.setdefault(example.doc, []).extend(found)
        for program in programs():
            run_program(program, url)
        if args.write:
            for doc, found in by_doc.items():
                changed = rewrite(doc, found)
                if changed:
                    print(f"{doc.relative_to(PROJECT)}: {changed} figure(s) rewritten")
    finally:
        if process is not None:
            process.terminate()
            process.wait(30)
    return 1 if differing and not args.write else 0


if __name__ == "__main__":
    sys.exit(main())
