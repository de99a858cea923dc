"""The documentation against the code: the generated reference is complete and current, every
page is in the site's navigation, every figure a page shows is committed and has the command
that makes it, and the README stays a page."""

import importlib.util
import os
import re

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DOCS = os.path.join(ROOT, "docs")


def _script(name):
    spec = importlib.util.spec_from_file_location(name, os.path.join(DOCS, "scripts", f"{name}.py"))
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def reference():
    return _script("gen_reference").pages()


def _rows(text: str) -> set:
    """The first cells of a page's table rows: `key` or `field`."""
    return {m.group(1) for m in re.finditer(r"^\| `([^`]+)`", text, re.M)}


def test_every_set_key_is_in_the_reference_with_unit_meaning_and_source(reference):
    from ehss_jax.scenarios import META, all_keys

    rows = _rows(reference["keys.md"])
    missing = sorted(set(all_keys()) - rows)
    assert not missing, f"keys the reference lacks: {missing}"
    for k in all_keys():
        unit, meaning, source = META[k]
        assert unit and meaning and source, k


def test_every_config_field_is_in_the_reference(reference):
    from ehss_jax.bench import config as bench_config
    from ehss_jax.bench import margin
    from ehss_jax.bench import tune as bench_tune
    from ehss_jax.runspec import DIST_FIELDS
    from ehss_jax.sweep import config as sweep_config
    from ehss_jax.tune import config as tune_config

    text = reference["configs.md"]
    rows = _rows(text)
    tables = {"": [sweep_config.TOP_KEYS, tune_config.TOP_KEYS, tune_config.PARAM_KEYS, tune_config.OBJECTIVE_KEYS,
                   tune_config.CONSTRAINT_KEYS, tune_config.FRONT_TUNE_KEYS, bench_config.TOP_KEYS,
                   bench_config.CONDITION_KEYS],
              "tune.": [tune_config.TUNE_KEYS, bench_tune.TUNE_KEYS], "margin.": [margin.MARGIN_KEYS]}
    for prefix, ts in tables.items():
        for t in ts:
            for name, (meaning, default) in t.items():
                assert f"{prefix}{name}" in rows, f"{prefix}{name}"
                assert meaning and default, name
    for dist in DIST_FIELDS:
        assert f"| `{dist}` |" in text, dist


def test_the_parsers_refuse_exactly_what_the_reference_omits(tmp_path, capsys):
    """The field tables are the parsers' allowed keys: a field they list parses past the
    unknown-key check, and one they do not is refused naming the table's fields."""
    from ehss_jax.cli import main
    from ehss_jax.sweep import config as sweep_config

    p = tmp_path / "s.toml"
    p.write_text('scenario = "fig4.10"\nnot_a_field = 1\n')
    assert main(["sweep", str(p), "--dry-run"]) == 2
    err = capsys.readouterr().err
    assert "not_a_field" in err and ", ".join(sweep_config.TOP_KEYS) in err


def test_the_committed_reference_is_current(reference):
    for name, text in reference.items():
        path = os.path.join(DOCS, "reference", name)
        assert open(path).read() == text, f"docs/reference/{name} is stale: python docs/scripts/gen_reference.py"


def _pages() -> list[str]:
    out = []
    for d, _, files in os.walk(DOCS):
        rel = os.path.relpath(d, DOCS)
        if rel.split(os.sep)[0] == "scripts" or rel == os.path.join("results", "tables"):  # scripts; included tables
            continue
        out += [os.path.relpath(os.path.join(d, f), DOCS) for f in files if f.endswith(".md")]
    return sorted(out)


def test_every_page_is_in_the_navigation():
    nav = open(os.path.join(ROOT, "mkdocs.yml")).read()
    listed = set(re.findall(r":\s*([\w./-]+\.md)\s*$", nav, re.M))
    assert set(_pages()) == listed, set(_pages()) ^ listed


def test_every_figure_shown_is_committed_and_has_its_command():
    figures = _script("figures").FIGURES
    shown = set()
    for page in _pages() + ["../README.md"]:
        text = open(os.path.join(DOCS, page)).read()
        for img in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", text):
            path = os.path.normpath(os.path.join(DOCS, os.path.dirname(page), img))
            assert os.path.isfile(path), (page, img)
            shown.add(os.path.relpath(path, DOCS))
            if page != "../README.md":  # each docs figure names the command that makes it
                assert f"figures.py {os.path.basename(path)}" in text, (page, img)
    assert shown <= set(figures), shown - set(figures)
    for name, (command, _) in figures.items():
        assert command.split()[0] == "ehss" or command.startswith("python benchmarks/"), name
        assert os.path.isfile(os.path.join(DOCS, name)), name


def test_the_readme_is_a_page_without_a_lab_notebook():
    text = open(os.path.join(ROOT, "README.md")).read()
    assert len(text.splitlines()) <= 250
    assert not re.search(r"\b20\d\d-\d\d-\d\d\b", text), "a dated measurement"
    assert not re.search(r"\b[0-9a-f]{7,40}\b", text), "a commit hash"
    assert not re.search(r"\b(issue|session) \d+", text, re.I), "how it was built"
    for cmd in ("pip install -e . && ehss sweep sweeps/default.toml", "pip install -e '.[test]' && python -m pytest -q -n 2"):
        assert cmd in text, cmd
