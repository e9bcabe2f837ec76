"""What a new user meets first: ``iik --version``, and a page at ``/`` pointing at the viewer and the API docs."""
from __future__ import annotations

import re
from importlib.metadata import version


def test_iik_version_prints_the_installed_version(run_iik):
    done = run_iik("--version")
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == f"iik {version('iik')}"


def test_the_root_page_links_the_viewer_and_the_docs(http):
    page = http.get("/", headers={"Accept": "text/html"})
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    links = set(re.findall(r'href="([^"]+)"', page.text))
    assert {"/viewer", "/docs"} <= links, links
    for link in links:  # every link on the page answers
        assert http.get(link).status_code == 200, link
    assert "cmu/right_leg" in page.text  # the models served are named


def test_a_json_client_at_the_root_gets_the_links_as_json(http):
    answer = http.get("/", headers={"Accept": "application/json"})
    assert answer.status_code == 200
    body = answer.json()
    assert "/viewer" in body["links"] and "/docs" in body["links"] and "cmu/right_leg" in body["models"]
    assert body["version"] == version("iik")
