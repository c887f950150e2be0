"""Hostile model files and configs. A ``.pt2`` whose archive asks torch to unpickle a weight is refused
before ``torch.export.load`` runs anything; a checkpoint or a training config that would build a model
of any size is refused before it allocates; training values a typo makes absurd are refused by the
config; and each refusal is one line."""

from __future__ import annotations

import json
import zipfile
from pathlib import Path

import pytest
import torch
import yaml

from lio.cli import main
from lio.data.simulator import simulate_dataset
from lio.errors import LioError
from tests.conftest import save_tiny_checkpoint


class _Payload:
    """Unpickling this writes ``marker`` (a file, never a shell command)."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.write_text, (self.marker, "the payload ran"))


def _lio(args: list) -> int:
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in args])
    return int(e.value.code or 0)


def _one_line(capsys, name: str) -> str:
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("lio: error:") and name in err[0], err
    return err[0]


def _craft_pt2(good: Path, out: Path, marker: Path) -> Path:
    """``good`` with its first weight replaced by a pickled payload and marked ``use_pickle``."""
    with zipfile.ZipFile(good) as z:
        members = {i.filename: z.read(i) for i in z.infolist()}
    config_name = next(n for n in members if n.endswith("data/weights/model_weights_config.json"))
    top = config_name[: -len("data/weights/model_weights_config.json")]
    config = json.loads(members[config_name])
    fqn, meta = next(iter(config["config"].items()))
    meta["use_pickle"] = True
    members[config_name] = json.dumps(config).encode()
    payload = out.parent / "payload.pt"
    torch.save(_Payload(marker), payload)
    members[top + "data/weights/" + meta["path_name"]] = payload.read_bytes()
    with zipfile.ZipFile(out, "w") as z:
        for name, data in members.items():
            z.writestr(name, data)
    return out


@pytest.fixture(scope="module")
def hostile(tmp_path_factory):
    d = tmp_path_factory.mktemp("hostile")
    data = d / "data"
    simulate_dataset(data, n_sequences=3, duration_s=10.0, seed=2, progress=False)
    good = d / "good.pt2"
    assert _lio(["export", "sim", good]) == 0
    marker = d / "pwned"
    crafted = _craft_pt2(good, d / "crafted.pt2", marker)
    return {"d": d, "data": data, "seq": sorted(data.glob("*.h5"))[0], "marker": marker, "crafted": crafted}


def test_the_crafted_archive_would_run_code_in_torch_alone(hostile, tmp_path):
    """The test's payload is real: torch's own loader runs it (in a copy, with its own marker)."""
    marker = tmp_path / "ran"
    crafted = _craft_pt2(hostile["d"] / "good.pt2", tmp_path / "c.pt2", marker)
    with pytest.raises(Exception):  # noqa: B017 - whatever torch does after the payload ran
        torch.export.load(str(crafted))
    assert marker.exists()


def test_every_command_refuses_a_pt2_that_asks_for_pickle(hostile, capsys):
    f, d, data = hostile["crafted"], hostile["d"], hostile["data"]
    commands = [
        ["filter", hostile["seq"], "--checkpoint", f, "--methods", "network", "--out", d / "o1"],
        ["evaluate", data, "--checkpoint", f, "--split", "test", "--methods", "network", "--out", d / "o2"],
        ["run", hostile["seq"], "--model", f, "--out", d / "o3"],
        ["tune", data, "--checkpoint", f, "--trials", "1", "--out", d / "o4"],
        ["calibrate", data, "--checkpoint", f, "--split", "train", "--out", d / "cal.yaml"],
    ]
    for argv in commands:
        assert _lio(argv) == 2, argv
        line = _one_line(capsys, f.name)
        assert "use_pickle" in line, line
        assert not hostile["marker"].exists(), f"the payload ran in lio {argv[0]}"


def test_the_good_export_still_loads(hostile):
    from network.model_files import load_exported

    net, meta = load_exported(hostile["d"] / "good.pt2")
    v, cov = net(torch.zeros(2, 6, meta["window_samples"]))
    assert v.shape == (2, 3) and cov.shape == (2, 3, 3)


def test_a_pt2_that_is_not_a_zip_is_one_line(hostile, capsys, tmp_path):
    bad = tmp_path / "x.pt2"
    bad.write_bytes(b"\x80\x05not a zip")
    argv = ["filter", hostile["seq"], "--checkpoint", bad, "--methods", "network", "--out", tmp_path / "o"]
    assert _lio(argv) == 2
    _one_line(capsys, bad.name)


def test_a_refused_pickle_checkpoint_is_one_line(hostile, capsys, tmp_path):
    import pickle

    ckpt = tmp_path / "x.ckpt"
    ckpt.write_bytes(pickle.dumps({"p": _Payload(hostile["marker"])}, protocol=5))
    argv = ["filter", hostile["seq"], "--checkpoint", ckpt, "--methods", "network", "--out", tmp_path / "o"]
    assert _lio(argv) == 2
    _one_line(capsys, ckpt.name)
    assert not hostile["marker"].exists()


# ------------------------------------------------------------------------------------------------
# Model size: bounded before anything is allocated


def test_build_model_refuses_a_model_of_any_size():
    from network.registry import MAX_PARAMETERS, build_model

    with pytest.raises(LioError, match="model.options.*widths"):
        build_model("ionext", widths=[200000] * 4)
    assert MAX_PARAMETERS >= 100_000_000


def test_a_checkpoint_that_demands_any_memory_is_refused(hostile, capsys, tmp_path):
    real = save_tiny_checkpoint(tmp_path / "real.ckpt")
    state = torch.load(real, map_location="cpu", weights_only=True)
    state["hyper_parameters"]["config"]["model"] = {"name": "ionext", "options": {"widths": [200000] * 4}}
    big = tmp_path / "big.ckpt"
    torch.save(state, big)
    capsys.readouterr()  # Lightning's lines from writing the tiny checkpoint
    argv = ["filter", hostile["seq"], "--checkpoint", big, "--methods", "network", "--out", tmp_path / "o"]
    assert _lio(argv) == 2
    line = _one_line(capsys, big.name)
    assert "model.options" in line and "widths" in line, line


def _train_yaml(tmp_path: Path, data: Path, section: str, values: dict) -> Path:
    from tests.conftest import tiny_train_doc

    doc = tiny_train_doc(max_epochs=1)
    doc["data"] = {**doc["data"], "dir": str(data)}
    doc[section] = {**doc.get(section, {}), **values}
    f = tmp_path / "hostile.yaml"
    f.write_text(yaml.safe_dump(doc))
    return f


@pytest.mark.parametrize(
    ("section", "values", "key"),
    [
        ("model", {"name": "ionext", "options": {"widths": [200000] * 4}}, "model.options"),
        ("trainer", {"accelerator": "cpu", "devices": 99}, "trainer.devices"),
        ("trainer", {"accelerator": "cpu", "devices": "99"}, "trainer.devices"),
        ("trainer", {"threads": 100000}, "trainer.threads"),
        ("optim", {"lr": 1.0e300}, "optim.lr"),
        ("optim", {"lr": 2.0}, "optim.lr"),
        ("optim", {"lr": float("inf")}, "optim.lr"),
        ("optim", {"min_lr": 1.0e300}, "optim.min_lr"),
        ("optim", {"weight_decay": 1.0e300}, "optim.weight_decay"),
        ("optim", {"grad_clip_norm": 1.0e300}, "optim.grad_clip_norm"),
        ("optim", {"batch_size": 10**12}, "optim.batch_size"),
        ("optim", {"max_epochs": 10**12}, "optim.max_epochs"),
        ("optim", {"seed": 2**40}, "optim.seed"),
        ("data", {"num_workers": 100000}, "data.num_workers"),
    ],
)
def test_lio_train_refuses_absurd_values(hostile, capsys, tmp_path, section, values, key):
    f = _train_yaml(tmp_path, hostile["data"], section, values)
    assert _lio(["train", f, "--out", tmp_path / "run"]) == 2
    line = _one_line(capsys, f.name)
    assert key in line, line
    assert not (tmp_path / "run").exists()


def test_gpu_accelerator_without_a_gpu_names_the_key(hostile, capsys, tmp_path):
    if torch.cuda.is_available():
        pytest.skip("this machine has a GPU")
    f = _train_yaml(tmp_path, hostile["data"], "trainer", {"accelerator": "gpu", "devices": 1})
    assert _lio(["train", f, "--out", tmp_path / "run"]) == 2
    assert "trainer.accelerator" in _one_line(capsys, f.name)


# ------------------------------------------------------------------------------------------------
# Error texts


def test_a_bad_imu_noise_preset_names_its_key_once():
    from filter.ekf import EkfConfig
    from lio.config import from_dict

    with pytest.raises(LioError) as e:
        from_dict(EkfConfig, {"imu": {"noise": "nope"}}, path="f.yaml")
    assert "imu.noise" in str(e.value) and "imu.imu" not in str(e.value), str(e.value)
