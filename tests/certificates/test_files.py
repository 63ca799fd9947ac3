"""``reachjax.certificates.files``: ``results.json`` and ``samples.npz`` written and read back, tampered
or non-standard files refused naming the file."""

import json
from pathlib import Path

import numpy as np
import pytest

from reachjax.simulate.rollouts import RolloutSettings
from reachjax.systems import make_system
from reachjax.verification import VerifySettings, verify
from reachjax.zoo import pretrained_path


@pytest.mark.slow
def test_verification_result_saves_and_loads_with_its_samples(tmp_path):
    import reachjax as rj

    system = make_system("dubins3d", "avoid")
    policy = rj.load_value_model(pretrained_path("dubins3d_expert_avoid"), system)
    settings = VerifySettings(n=64, epsilon=0.3, beta=0.05, volume_samples=4096, iterative_rounds=0,
                              sample_size_fractions=(1.0,))
    result = verify(policy, settings, rollout_settings=RolloutSettings(dt=0.05, chunk_size=64), progress=False,
                    return_samples=True)
    assert isinstance(result, rj.Verification) and result.samples["states"].shape == (64, 3)
    assert result.samples["violations"].sum() == result.learned_set.k
    assert np.all(result.samples["values"] >= 0)  # every sweep sample lies in {V >= 0}
    rj.save_verification(result, tmp_path)
    back = rj.load_verification(tmp_path)
    assert back.certificate == result.certificate and back.to_json() == json.loads(json.dumps(result.to_json()))
    for key, value in result.samples.items():
        np.testing.assert_array_equal(back.samples[key], value)
    with pytest.raises(FileNotFoundError):
        rj.load_verification(tmp_path / "nothing")


SCHEMA1 = Path(__file__).resolve().parents[1] / "data" / "schema1"


@pytest.mark.parametrize("edit,match", [
    (lambda d: d.update(schema_version=-1), "schema_version -1; expected an integer from 1 to 2"),
    (lambda d: d.update(schema_version=3), "schema_version 3; this reachjax reads up to 2"),
    (lambda d: d.update(schema_version="2"), "schema_version '2'"),
    (lambda d: d.pop("certified"), "not a schema-1 results file"),
])
def test_tampered_results_files_are_refused_naming_the_file(tmp_path, edit, match):
    import reachjax as rj

    data = json.loads((SCHEMA1 / "results.json").read_text())
    edit(data)
    (tmp_path / "results.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match=match) as err:
        rj.load_verification(tmp_path)
    assert str(tmp_path) in str(err.value)


def test_non_standard_json_and_deep_nesting_are_refused(tmp_path):
    import reachjax as rj

    text = (SCHEMA1 / "results.json").read_text().replace('"epsilon": 0.05', '"epsilon": NaN', 1)
    (tmp_path / "results.json").write_text(text)
    with pytest.raises(ValueError, match="holds the token NaN"):
        rj.load_verification(tmp_path)
    (tmp_path / "results.json").write_text("[" * 100_000 + "]" * 100_000)
    with pytest.raises(ValueError, match=r"results\.json"):
        rj.load_verification(tmp_path)
    (tmp_path / "results.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match="JSON object"):
        rj.load_verification(tmp_path)


@pytest.mark.parametrize("text,fragment", [
    ('{"schema_version": 1, "certified": NaN}', "holds the token NaN"),
    ('{"schema_version": 1, "epsilon": -Infinity}', "holds the token -Infinity"),
    ('{"schema_version": -1}', "schema_version -1; expected an integer from 1 to 2"),
    ('{"schema_version": "1"}', "schema_version '1'; expected an integer from 1 to 2"),
    ('{"schema_version": 1.5}', "schema_version 1.5; expected an integer from 1 to 2"),
    ('{"schema_version": true}', "schema_version True; expected an integer from 1 to 2"),
    ('{"schema_version": 7}', "schema_version 7; this reachjax reads up to 2"),
    ('[["schema_version", 1]]', "must hold a JSON object at the top level, not a list"),
    ("[" * 100_000 + "]" * 100_000, "nests too deeply"),
    ('{"schema_version": 1', "is not valid JSON"),
    (b"\xff\xfe{}", "is not UTF-8 text"),
])
def test_tampered_results_files_are_clear_errors_naming_the_file(tmp_path, text, fragment):
    from reachjax.certificates.files import load_verification

    path = tmp_path / "results.json"
    path.write_bytes(text if isinstance(text, bytes) else text.encode())
    with pytest.raises(ValueError) as info:
        load_verification(tmp_path)
    message = str(info.value)
    assert message.startswith(f"results file {path} ") and fragment in message and "\n" not in message, message
