"""``reachjax.certificates.results``: the ``results.json`` format, schema 1 and 2, every field checked
by file and field name."""

import json
import re
from pathlib import Path

import pytest

SCHEMA1 = Path(__file__).resolve().parents[1] / "data" / "schema1"


def test_a_results_file_of_schema_1_loads_as_a_verification():
    import reachjax as rj

    old = json.loads((SCHEMA1 / "results.json").read_text())
    back = rj.load_verification(SCHEMA1)
    cert = old["certified"]
    assert back.certificate.certified == cert["certified"] and back.certificate.level == cert["level"]
    assert (back.certificate.k, back.certificate.n, back.certificate.epsilon) == (cert["k"], cert["n"],
                                                                                cert["epsilon"])
    assert back.certificate.volume.estimate == cert["volume_interval"]["estimate"] == cert["volume"]
    assert back.learned_set.k == old["learned_set"]["k"] and back.learned_volume.count == old["learned_volume"]["count"]
    assert set(back.diagnostics) == set(old["procedures"])
    assert back.baseline.k_per_round == tuple(old["iterative_baseline"]["k_per_round"])
    assert back.per_level_selection is not None and not back.per_level_selection.valid
    assert len(back.sweep) == len(old["sweep"]) and back.sweep[0].k == old["sweep"][0]["k"]
    # and it writes as schema 2, which reads back to the same object
    again = rj.Verification.from_json(json.loads(json.dumps(back.to_json())))
    assert again.certificate == back.certificate and again.to_json() == json.loads(json.dumps(back.to_json()))


def _schema2():
    import reachjax as rj

    return json.loads(json.dumps(rj.load_verification(SCHEMA1).to_json()))


def _set(path, value):
    def edit(d):
        *head, last = path
        for key in head:
            d = d[key]
        d[last] = value
    return edit


def _drop(path):
    def edit(d):
        *head, last = path
        for key in head:
            d = d[key]
        del d[last]
    return edit


@pytest.mark.parametrize("edit,field", [
    (_set(("certificate", "certified"), "false"), "certificate.certified"),
    (_set(("certificate", "certified"), 1), "certificate.certified"),
    (_drop(("certificate", "certified")), "certificate.certified"),
    (_drop(("certificate", "valid")), "certificate.valid"),
    (_set(("certificate", "k"), 7.9), "certificate.k"),
    (_set(("certificate", "n"), True), "certificate.n"),
    (_set(("certificate", "epsilon"), "inf"), "certificate.epsilon"),
    (_set(("certificate", "epsilon"), "BIG"), "certificate.epsilon"),
    (_set(("certificate", "epsilon"), 5.0), "certificate.epsilon"),
    (_set(("certificate", "k"), -3), "certificate.k"),
    (_set(("certificate", "k"), 301), "certificate.k"),
    (_set(("certificate", "k"), "BIG"), "certificate.k"),
    (_set(("certificate", "volume", "estimate"), 1.7), "certificate.volume.estimate"),
    (_drop(("certificate", "volume", "low")), "certificate.volume.low"),
    (_set(("certificate", "volume", "low"), 0.95), "certificate.volume"),
    (_set(("certificate",), "x"), "certificate"),
    (_set(("certificate", "surprise"), 1), "certificate.surprise"),
    (_set(("surprise",), 1), "surprise"),
    (_set(("procedures",), {}), "procedures"),
    (_set(("certificate", "volume_interval"), {}), "certificate.volume_interval"),
    (_set(("learned_set", "k"), 400), "learned_set.k"),
    (_set(("learned_volume", "count"), 4097), "learned_volume.count"),
    (_set(("sweep", 0, "epsilon"), -0.1), "sweep[0].epsilon"),
    (_set(("baseline", "rounds"), False), "baseline.rounds"),
    (_set(("timings", "total_s"), "fast"), "timings.total_s"),
    (_set(("mode",), "sideways"), "mode"),
    (_drop(("system",)), "system"),
])
def test_a_results_field_that_does_not_fit_is_refused_by_file_and_field(tmp_path, edit, field):
    import reachjax as rj

    data = _schema2()
    edit(data)
    (tmp_path / "results.json").write_text(json.dumps(data).replace('"BIG"', "1e400"))  # JSON's overflow to inf
    with pytest.raises(ValueError) as err:
        rj.load_verification(tmp_path)
    assert str(tmp_path / "results.json") in str(err.value) and f"field {field}" in str(err.value)


@pytest.mark.parametrize("edit,field", [
    (_drop(("certified", "certified")), "certified.certified"),
    (_set(("certified", "certified"), "false"), "certified.certified"),
    (_set(("procedures", "split", "k"), 7.5), "procedures.split.k"),
    (_set(("certificate",), {}), "certificate"),
])
def test_a_schema_1_field_that_does_not_fit_is_refused(tmp_path, edit, field):
    import reachjax as rj

    data = json.loads((SCHEMA1 / "results.json").read_text())
    edit(data)
    (tmp_path / "results.json").write_text(json.dumps(data))
    with pytest.raises(ValueError, match=rf"results\.json.*field {re.escape(field)}"):
        rj.load_verification(tmp_path)


def test_a_whole_number_written_as_a_float_still_reads():
    import reachjax as rj

    data = _schema2()
    data["certificate"]["k"], data["certificate"]["n"] = 0.0, 300.0
    cert = rj.Verification.from_json(data).certificate
    assert (cert.k, cert.n) == (0, 300) and type(cert.k) is int


SCHEMA2 = Path(__file__).resolve().parents[1] / "data" / "schema2"


def test_the_settings_record_gives_back_the_typed_settings_and_keeps_unknown_entries():
    import reachjax as rj
    from reachjax.certificates.results import SettingsRecord

    for directory in (SCHEMA1, SCHEMA2):
        back = rj.load_verification(directory)
        assert isinstance(back.settings, SettingsRecord)
        assert rj.VerifySettings.from_record(back.settings) == rj.VerifySettings(
            n=300, epsilon=0.05, beta=0.01, volume_samples=4096, iterative_rounds=1, sample_size_fractions=(
                0.0625, 0.25, 1.0))
        assert rj.RolloutSettings.from_record(back.settings) == rj.RolloutSettings(dt=0.02, horizon=1.0, chunk_size=64)
        assert (back.settings.epsilon, back.settings.beta, back.settings.n, back.settings.dt) == (0.05, 0.01, 300, 0.02)
        assert back.settings["checkpoint"] == "checkpoints/dubins3d_expert_avoid.pth"  # an entry of no settings class
    data = json.loads((SCHEMA2 / "results.json").read_text())
    written = rj.Verification.from_json(data).to_json()
    assert written.pop("guarantee").startswith("With confidence at least 1 - 0.01")  # recomputed, not read
    assert written == data  # a schema-2 file of before the guarantee key writes back the same otherwise
    # entries a newer reachjax adds (a disturbance, a time grid) survive the round trip untouched
    data["settings"].update(disturbance={"kind": "box", "bound": [0.1, 0.2]}, times=[0.0, 0.5, 1.0])
    again = rj.Verification.from_json(json.loads(json.dumps(rj.Verification.from_json(data).to_json())))
    assert again.settings["disturbance"] == {"kind": "box", "bound": [0.1, 0.2]} and again.settings["times"] == [
        0.0, 0.5, 1.0]
    assert again.settings == data["settings"] and rj.VerifySettings.from_record(again.settings).n == 300
    record = again.settings.with_entries(n=7)
    assert record.n == 7 and again.settings.n == 300 and isinstance(record, SettingsRecord)
    record.to_json()["disturbance"]["kind"] = "edited"
    assert record["disturbance"]["kind"] == "box"  # to_json is a copy
    with pytest.raises(ValueError, match=r"settings\.epsilon"):
        rj.Verification.from_json({**data, "settings": {**data["settings"], "epsilon": "0.05"}})
    with pytest.raises(KeyError, match="no 'epsilon' entry"):
        _ = SettingsRecord({"n": 3}).epsilon
    with pytest.raises(TypeError, match="SettingsRecord or a mapping"):
        rj.VerifySettings.from_record([("n", 3)])
