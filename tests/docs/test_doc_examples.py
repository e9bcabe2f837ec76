"""Every quick command example of README.md and docs/ (see doc_examples.py for which) runs as
written against the shipped models, and the figures its output sketch shows are the ones the
command prints; every Python example that talks to a server runs. When the models change:
``.venv/bin/python tests/docs/doc_examples.py --write``."""
from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))

import doc_examples  # noqa: E402

EXAMPLES = doc_examples.all_examples()


@pytest.fixture(scope="module")
def server_url(tmp_path_factory):
    process, url = doc_examples.start_server(tmp_path_factory.mktemp("doc-examples") / "serve.log")
    yield url
    process.terminate()
    process.wait(30)


def test_the_examples_users_copy_first_are_among_those_run():
    where = {e.where.split(":")[0] for e in EXAMPLES}
    assert {"README.md", "docs/service.md", "docs/cli.md", "docs/engines.md"} <= where, where
    assert sum(len(e.sketch_lines) > 0 for e in EXAMPLES) >= 10


@pytest.mark.parametrize("example", EXAMPLES, ids=[e.where for e in EXAMPLES])
def test_example_runs_and_prints_the_figures_shown(example, server_url):
    output = doc_examples.run(example, server_url)
    assert output.strip(), f"{example.where}: `{example.command}` printed nothing"
    wrong = [f"{f.what} shown {f.shown}, printed {f.actual!r}" for f in doc_examples.figures(example, output) if not f.ok]
    assert not wrong, (f"{example.where}: {'; '.join(wrong)} (if the models changed, regenerate with "
                       f".venv/bin/python tests/docs/doc_examples.py --write)")


PROGRAMS = doc_examples.programs()


@pytest.mark.parametrize("program", PROGRAMS, ids=[p.where for p in PROGRAMS])
def test_python_example_runs(program, server_url):
    doc_examples.run_program(program, server_url)
