"""The studies' table (``experiments.targets``): every entry builds its study, names a Makefile
target that runs that module, and the run folder is where that target writes."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from experiments.targets import STUDY_TARGETS, study_target

MAKEFILE = (Path(__file__).resolve().parents[1] / "Makefile").read_text()


@pytest.mark.parametrize("name", sorted(STUDY_TARGETS))
def test_each_entry_builds_its_study_and_its_make_target_runs_that_module(name):
    target = STUDY_TARGETS[name]
    assert target.build("smoke").name == name
    rule = re.search(rf"^{re.escape(target.make_target)}:.*\n\t(.*)$", MAKEFILE, re.MULTILINE)
    assert rule is not None, f"no Makefile target {target.make_target!r}"
    assert f"-m experiments.{target.module} $(STUDY_ARGS)" in rule.group(1)


def test_the_run_folder_is_where_the_makefile_writes():
    # STUDY_ARGS: --out runs/$@$(if $(filter-out quick,$(PRESET)),_$(PRESET))_seed$(SEED)
    assert "--out runs/$@$(if $(filter-out quick,$(PRESET)),_$(PRESET))_seed$(SEED)" in MAKEFILE
    nogo = study_target("rocket_landing_nogo")
    assert nogo.run_dir("runs", 12) == Path("runs/rocket-nogo_seed12")
    assert nogo.run_dir("runs", 10, "paper-eps") == Path("runs/rocket-nogo_paper-eps_seed10")


def test_an_unknown_study_names_the_known_ones():
    with pytest.raises(ValueError, match="study must be one of multivehicle, dubins3d, rocket_landing"):
        study_target("rocket")
