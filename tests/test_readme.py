"""The README's test command is the one CI runs, and the docs it links exist."""
import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_ci_runs_the_readme_test_command():
    readme = (ROOT / "README.md").read_text()
    block = re.search(r"## Set up\n```bash\n(.*?)```", readme, re.S).group(1).splitlines()
    test_cmd = block[-1].strip()
    ci_lines = [l.strip() for l in (ROOT / ".ci" / "run").read_text().splitlines()]
    assert test_cmd in ci_lines, f"CI does not run the README test command {test_cmd!r}"


def test_readme_doc_links_exist():
    readme = (ROOT / "README.md").read_text()
    links = re.findall(r"\]\((docs/[^)]+)\)", readme)
    assert links, "README links no docs"
    missing = [l for l in links if not (ROOT / l).exists()]
    assert not missing, f"README links missing docs: {missing}"


def test_the_files_conftest_schedules_first_exist():
    import conftest
    missing = [name for name in conftest.HEAVY_FIRST if not (ROOT / "tests" / name).exists()]
    assert not missing, f"tests/conftest.py HEAVY_FIRST names files that are gone: {missing}"
