"""The built-in layout pinned, before the corridor becomes a sequence of zones (issue 15):
the scenario hashes of mcity and of every built-in study's variants (studies resume by them),
the networks' plain XML given to netconvert, and the demand tables. A refactor of the layout
must leave each of these literals unchanged; a deliberate change of the layout updates them
(and says so in its commit)."""

from __future__ import annotations

import hashlib
from pathlib import Path

from cavcoord.demand import generate_demand
from cavcoord.network import _layout, _netconvert_options, _write_plain_xml
from cavcoord.scenario import builtin_names, load_scenario
from cavcoord.study import load_study, resolve_study

MCITY_HASH = "315963adeaa9aeccaad61dc17058a4d0a456e4eede9fb155bfcc2f7e97bc576b"
VARIANT_HASHES = "9f6f1bdc95b8af9c11c667ce478b0bdb03ce2415032a87775f85425b8f102728"
PLAIN_XML = "dc5cfd3bc012852326f43ff66dae52d8f7e1caeaa07dc664c6d42edeff4490cb"
DEMAND = "9507f6d24344d040a8f02d5086b16eb250e5d0eb1bdd7b08c51181fd02afe35d"


# the built-in studies on mcity (those added with new scenarios have their own tests)
PINNED_STUDIES = ("faults", "paper", "sensitivity")


def test_the_pinned_studies_are_every_built_in_study_on_mcity():
    on_mcity = [n for n in builtin_names("studies") if load_study(n).scenario == "mcity"]
    assert tuple(on_mcity) == PINNED_STUDIES


def _variants():
    for name in PINNED_STUDIES:
        resolved = resolve_study(load_study(name))
        for variant, scenario in sorted(resolved.variants.items()):
            yield name, variant, scenario


def test_the_scenario_hashes_of_mcity_and_every_built_in_variant_are_pinned():
    assert load_scenario("mcity").content_hash() == MCITY_HASH
    digest = hashlib.sha256()
    for name, variant, scenario in _variants():
        digest.update(f"{name}|{variant}|{scenario.content_hash()}\n".encode())
    assert digest.hexdigest() == VARIANT_HASHES


def test_the_networks_of_every_built_in_variant_are_pinned(tmp_path):
    networks = set()
    for i, (_, _, scenario) in enumerate(_variants()):
        folder = tmp_path / str(i)
        folder.mkdir()
        files = _write_plain_xml(_layout(scenario), scenario, folder, lengths=None)
        one = hashlib.sha256()
        for key in sorted(files):
            one.update(Path(files[key]).read_bytes())
        one.update(" ".join(_netconvert_options(scenario)).encode())
        networks.add(one.hexdigest())
    assert len(networks) == 3  # mcity, and two variants that change its geometry
    digest = hashlib.sha256()
    for one in sorted(networks):
        digest.update(one.encode())
    assert digest.hexdigest() == PLAIN_XML


def test_the_demand_tables_of_mcity_are_pinned():
    scenario = load_scenario("mcity")
    digest = hashlib.sha256()
    for volume in ("high", "medium", "low"):
        for penetration in (0.0, 50.0, 100.0):
            table = generate_demand(scenario, volume, penetration, 1, 600.0)
            digest.update(table.to_csv(index=False).encode())
    assert digest.hexdigest() == DEMAND
