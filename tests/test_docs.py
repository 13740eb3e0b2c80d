"""The manual: the generated reference is the code's, it names every key the loaders accept, and every
relative link of the README and of docs/ resolves.

The accepted keys are read from the loaders themselves, not from the generator: each table gets an unknown
key, and the loader's message lists the keys it expected ("unknown key (expected one of a, b, c)"), as it
lists the kinds it knows for an unknown ``kind``. A key added to a loader without a reference entry fails.
"""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

import pytest
from conftest import ROOT, SCENARIOS

from turret_stab.errors import ScenarioError
from turret_stab.scenario import parse_scenario
from turret_stab.schema_doc import reference
from turret_stab.study import load_study

DOCS = ROOT / "docs"
REFERENCE = DOCS / "reference.md"
UNKNOWN = "zz_not_a_key"


def test_the_committed_reference_is_the_generated_one():
    """Regenerate with ``python -m turret_stab.schema_doc > docs/reference.md``."""
    assert REFERENCE.read_text(encoding="utf-8") == reference(), "docs/reference.md is stale: regenerate it"


def test_a_users_registered_kind_does_not_change_the_reference():
    """A plugin's kinds are its own to document: the reference is the package's whatever was imported."""
    from dataclasses import dataclass

    from turret_stab.friction import FRICTION_MODELS, register
    from turret_stab.params import param

    @register("zz_user_kind")
    @dataclass(frozen=True, slots=True, kw_only=True)
    class UserKind:
        level: float = param(0.1, unit="N m", doc="a user's level")

    try:
        assert reference() == REFERENCE.read_text(encoding="utf-8")
    finally:
        FRICTION_MODELS.pop("zz_user_kind")


def _sections() -> dict[str, set[str]]:
    """Heading -> the keys of the table rows under it (up to the next heading), for the scenario part and the
    study part apart (their headings repeat: "Top level")."""
    out: dict[str, set[str]] = {}
    part, heading = "", ""
    for line in REFERENCE.read_text(encoding="utf-8").splitlines():
        if line.startswith("## "):
            part = line[3:]
        if line.startswith("#"):
            heading = f"{part}: {line.lstrip('#').strip()}"
            out.setdefault(heading, set())
        elif found := re.match(r"\| `([^`]+)` \|", line):
            out[heading].add(found.group(1))
    return out


def _expected(problems: list[str], where: str) -> list[str]:
    """The keys the loader's message for the unknown key at ``where`` lists."""
    for line in problems:
        if f"{where}: unknown key (expected " in line or f"{where}: unknown key (expected one of " in line:
            listed = line.split("(expected ", 1)[1].removeprefix("one of ")
            return [k.strip() for k in re.split(r"\)|;", listed)[0].split(",")]
    raise AssertionError(f"no unknown-key message for {where} in {problems}")


def _kinds(problems: list[str], where: str) -> list[str]:
    for line in problems:
        if f"{where}.kind: unknown kind" in line:
            return [k.strip() for k in line.split("expected one of ", 1)[1].split(")")[0].split(",")]
    raise AssertionError(f"no unknown-kind message for {where} in {problems}")


def _problems(doc: dict, source: str = "probe.toml") -> list[str]:
    with pytest.raises(ScenarioError) as caught:
        parse_scenario(doc, source)
    return caught.value.problems


def _doc(name: str) -> dict:
    return tomllib.loads((SCENARIOS / f"{name}.toml").read_text(encoding="utf-8"))


def _with(doc: dict, dotted: str, value) -> dict:
    """A copy of ``doc`` with ``dotted`` set (tables created), ``observer[0]`` naming the first entry."""
    import copy

    out = copy.deepcopy(doc)
    node = out
    *tables, key = dotted.split(".")
    for name in tables:
        node = node[name[:-3]][0] if name.endswith("[0]") else node.setdefault(name, {})
    node[key] = value
    return out


def _scenario_keys() -> dict[str, list[str]]:
    """Reference heading -> the keys the scenario loader accepts in that table, each kind of a ``kind`` table
    on its own, every list read from the loader's messages."""
    one, two = _doc("paper_fig5"), _doc("two_axis_terrain")
    accepted: dict[str, list[str]] = {}
    top = _expected(_problems(_with(one, UNKNOWN, 1)), f"probe.toml: {UNKNOWN}")
    accepted["Top level"] = top
    tables = {"sim": "sim", "sensors": "sensors", "controller": "controller", "compensation": "compensation",
              "drive": "drive", "excitation": "excitation"}  # fmt: skip
    for table, heading in tables.items():
        accepted[f"[{heading}]"] = _expected(_problems(_with(one, f"{table}.{UNKNOWN}", 1)), f"{table}.{UNKNOWN}")
    for table, heading in (("gun", "[gun]"), ("vehicle", "[vehicle]")):
        accepted[heading] = _expected(_problems(_with(two, f"{table}.{UNKNOWN}", 1)), f"{table}.{UNKNOWN}")
    axis = _expected(_problems(_with(two, f"azimuth.{UNKNOWN}", 1)), f"azimuth.{UNKNOWN}")
    accepted["[azimuth] and [elevation]"] = [k for k in axis if k not in top]  # the axis tables are top-level ones
    for table, base in (("friction", one), ("hull", two)):
        for kind in _kinds(_problems(_with(base, f"{table}.kind", UNKNOWN)), table):
            doc = _with(base, table, {"kind": kind, UNKNOWN: 1})
            keys = _expected(_problems(doc), f"{table}.{UNKNOWN}")
            accepted[f'[{table}] kind = "{kind}"'] = [k for k in keys if k != "kind"]
    for kind in _kinds(_problems(_with(one, "observer[0].kind", UNKNOWN)), "observer[0]"):
        doc = {**one, "observer": [{"kind": kind, "name": "probe", UNKNOWN: 1}], "compensation": {}}
        doc["controller"] = {"feedback": "measured"}
        keys = _expected(_problems(doc), f"observer[0].{UNKNOWN}")
        accepted[f'[[observer]] kind = "{kind}"'] = [k for k in keys if k != "kind"]
    return accepted


def test_every_key_the_scenario_loader_accepts_is_in_the_reference():
    sections = {k.split(": ", 1)[1]: v for k, v in _sections().items() if k.startswith("Scenario files: ")}
    accepted = _scenario_keys()
    assert len(accepted) >= 20  # tables, friction and hull kinds, observer kinds
    assert {"lugre", "terrain", "dob"} <= {re.sub(r'.*"(\w+)"', r"\1", h) for h in accepted}
    for heading, keys in accepted.items():
        assert heading in sections, f"the reference has no section {heading!r}"
        if heading == "Top level":  # its tables each have a section of their own
            tables = [k for k in keys if k not in sections["Top level"]]
            missing = [t for t in tables if not any(f"[{t}]" in h for h in sections)]
            assert not missing, f"tables without a section: {missing}"
            keys = [k for k in keys if k not in tables]
        missing = sorted(set(keys) - sections[heading])
        assert not missing, f"{heading}: keys the loader accepts but the reference lacks: {missing}"
        assert keys, heading


def _study_problems(tmp_path: Path, text: str) -> list[str]:
    path = tmp_path / "probe_study.toml"
    base = (SCENARIOS / "paper_fig5.toml").as_posix()
    path.write_text(f'name = "probe"\nbase = "{base}"\n{text}', encoding="utf-8")
    with pytest.raises(ScenarioError) as caught:
        load_study(path)
    return caught.value.problems


def test_every_key_the_study_loader_accepts_is_in_the_reference(tmp_path):
    sections = {k.split(": ", 1)[1]: v for k, v in _sections().items() if k.startswith("Study files: ")}
    top = _study_problems(tmp_path, f"{UNKNOWN} = 1\n")
    listed = top[0].split("(expected one of ", 1)[1].rstrip(")").split(", ")
    tune = sections["Top level"]
    assert "space" in listed and set(listed) <= tune, sorted(set(listed) - tune)
    variant = _study_problems(tmp_path, f'[[variant]]\nname = "v"\n{UNKNOWN} = 1\n')
    assert _expected(variant, f"variant[0].{UNKNOWN}") == ["name", "overrides"]
    assert {"name", "overrides"} <= sections["[[variant]]"]
    sweep = _study_problems(tmp_path, f'kind = "sweep"\n[[sweep]]\nkey = "seed"\nvalues = [1, 2]\n{UNKNOWN} = 1\n')
    keys = _expected(sweep, f"sweep[0].{UNKNOWN}")
    assert "logspace" in keys and set(keys) <= sections["[[sweep]]"], keys
    for distribution in ("uniform", "normal", "lognormal"):
        text = f'kind = "monte_carlo"\nseeds = 2\n[uncertain."friction.coulomb"]\ndistribution = "{distribution}"\n'
        found = _study_problems(tmp_path, f"{text}{UNKNOWN} = 1\n")
        keys = _expected(found, f"uncertain.friction.coulomb.{UNKNOWN}")
        assert len(keys) == 4 and set(keys) <= sections['[uncertain."KEY"]'], (distribution, keys)
    for spec in ('type = "float"\nlow = 1.0\nhigh = 2.0', 'type = "choice"\nchoices = [1, 2]'):
        text = f'kind = "tune"\nmetric = "rate_rms"\n[space."observer.obs2.k1"]\n{spec}\n{UNKNOWN} = 1\n'
        keys = _expected(_study_problems(tmp_path, text), f"space.observer.obs2.k1.{UNKNOWN}")
        assert "type" in keys and set(keys) <= sections['[space."KEY"]'], keys


def test_the_reference_states_the_papers_values_and_units():
    """Eq. (22)'s friction and Eq. (23)'s controller, as the paper gives them (not from the code)."""
    text = REFERENCE.read_text(encoding="utf-8")
    assert "| `coulomb` | number | `0.05` | N m | >= 0 |" in text
    assert "| `stribeck_decay` | number | `138.0` | s/rad |" in text
    assert f"| `num` | array of numbers | `[{1.509e5!r}, {1.509e5 * 103.6!r}]` |" in text
    assert "| `k2` | number | required | 1/s^2 | > 0 |" in text


def _anchors(text: str) -> set[str]:
    """GitHub's heading anchors: lowercased, punctuation but '-' and '_' dropped, spaces as '-', repeats
    numbered."""
    seen: dict[str, int] = {}
    out = set()
    body = re.sub(r"```.*?```", "", text, flags=re.S)
    for heading in re.findall(r"^#+ (.+)$", body, re.M):
        slug = re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return out


PAGES = [ROOT / "README.md", *sorted(DOCS.glob("*.md"))]


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_relative_link_resolves(page):
    text = page.read_text(encoding="utf-8")
    prose = re.sub(r"```.*?```", "", text, flags=re.S)
    links = re.findall(r"\]\(([^)\s]+)\)", prose)
    assert page.name != "README.md" or len(links) >= 10
    for link in links:
        if re.match(r"[a-z]+:", link):  # https:, mailto:
            continue
        target, _, anchor = link.partition("#")
        path = (page.parent / target).resolve() if target else page
        assert path.exists(), f"{page.name}: {link}: no such file"
        assert ROOT in path.parents or path == ROOT, f"{page.name}: {link}: outside the repository"
        if anchor:
            assert path.suffix == ".md", f"{page.name}: {link}: an anchor into a file that is not Markdown"
            assert anchor in _anchors(path.read_text(encoding="utf-8")), f"{page.name}: {link}: no such heading"


def test_the_docs_have_a_contents_page_that_links_every_page():
    index = (DOCS / "README.md").read_text(encoding="utf-8")
    for page in DOCS.glob("*.md"):
        if page.name != "README.md":
            assert f"]({page.name})" in index, f"docs/README.md does not link {page.name}"
            assert page.read_text(encoding="utf-8").startswith("# "), f"{page.name} has no title"


def test_no_page_points_at_a_folder_a_clone_lacks():
    for path in [*PAGES, *ROOT.glob("tests/*.py"), *ROOT.glob("turret_stab/*.py"), *ROOT.glob("scenarios/**/*.toml")]:
        assert "shared/" + "seed" not in path.read_text(encoding="utf-8"), path
