"""``--backend onnx``: the same labels as torch on real files, and one-line errors for what it cannot run."""

from __future__ import annotations

import json
from pathlib import Path

import laspy
import numpy as np
import pytest
from typer.testing import CliRunner

from fgcloud.cli.main import app
from tests.conftest import SAMPLE, shared

pytest.importorskip("onnxruntime", reason="onnxruntime is the [onnx] extra")
runner = CliRunner()

#: three real files from three countries (MANIFEST: IGN LiDAR HD, AHN4, Danish DHM)
AGREEMENT_FILES = ("als/ign/Semis_2022_0906_6665_LA93_IGN69_ok.laz", "als/nl/ahn_2386_9702.laz",
                   "als/dk/1km_6076_548.laz")


def segment(args: list[str]) -> None:
    result = runner.invoke(app, ["segment", *args, "-q", "--force"])
    assert result.exit_code == 0, result.output


@pytest.mark.parametrize("rel", AGREEMENT_FILES)
def test_onnx_labels_agree_with_torch_on_real_files(rel, shipped_exports, tmp_path):
    src = shared(rel)
    segment([str(src), "-o", str(tmp_path / "torch.laz"), "--backend", "torch", "--write", "extra-dim",
             "--probabilities", "--report", str(tmp_path / "torch.json")])
    segment([str(src), "-o", str(tmp_path / "onnx.laz"), "--weights", str(shipped_exports["onnx"]), "--write",
             "extra-dim", "--probabilities", "--report", str(tmp_path / "onnx.json")])
    a, b = laspy.read(tmp_path / "torch.laz"), laspy.read(tmp_path / "onnx.laz")
    assert len(a.points) == len(b.points) > 10_000
    agree = (np.asarray(a["pred_class"]) == np.asarray(b["pred_class"])).mean()
    assert agree >= 0.999, f"{rel}: {agree:.5f} of points agree"
    assert np.abs(np.asarray(a["confidence"]) - np.asarray(b["confidence"])).max() < 1e-3
    assert json.loads((tmp_path / "onnx.json").read_text())["backend"] == "onnx"
    assert json.loads((tmp_path / "torch.json").read_text())["backend"] == "torch"


def test_a_checkpoint_on_backend_onnx_is_exported_in_memory(tmp_path):
    """--backend onnx with a checkpoint that has no export beside it (a copy of the shipped one; a stale
    .onnx beside it does not count): exported on the fly, the same labels as torch, nothing left behind."""
    import shutil

    from fgcloud.models.pretrained import resolve_weights

    folder = tmp_path / "w"
    folder.mkdir()
    weights = shutil.copy(resolve_weights(None), folder / "copy.pt")
    (folder / "copy.onnx").write_bytes(b"not the export of copy.pt")
    segment([str(SAMPLE), "-o", str(tmp_path / "torch.laz")])
    result = runner.invoke(app, ["segment", str(SAMPLE), "-o", str(tmp_path / "onnx.laz"), "--backend", "onnx", "-q",
                                 "--weights", str(weights)])
    assert result.exit_code == 0, result.output
    assert "exporting copy.pt to ONNX" in result.output
    a, b = laspy.read(tmp_path / "torch.laz"), laspy.read(tmp_path / "onnx.laz")
    assert (np.asarray(a.classification) == np.asarray(b.classification)).mean() >= 0.999
    assert sorted(p.name for p in tmp_path.iterdir()) == ["onnx.laz", "torch.laz", "w"]
    assert sorted(p.name for p in folder.iterdir()) == ["copy.onnx", "copy.pt"]


@pytest.mark.parametrize("name", ["fgnet-v0-ign-dtm", "fgnet-v0-ign", "fgnet-v0-multi"])
def test_the_shipped_model_has_its_export_in_the_package(tmp_path, name):
    """Each shipped .onnx was exported from its checkpoint's exact bytes, so --backend onnx uses it at once
    (no 20 s export) and labels as torch does."""
    from fgcloud.inference.backends import read_onnx, sha256
    from fgcloud.models.pretrained import resolve_weights

    weights = Path(resolve_weights(name))
    _, meta = read_onnx(weights.with_suffix(".onnx"))
    assert meta["weights_sha256"] == sha256(weights), f"re-export: fgcloud export -w {name} -o {weights.with_suffix('.onnx')}"
    segment([str(SAMPLE), "-o", str(tmp_path / "torch.laz"), "--weights", name])
    result = runner.invoke(app, ["segment", str(SAMPLE), "-o", str(tmp_path / "onnx.laz"), "--backend", "onnx", "-q",
                                 "--weights", name, "--report", str(tmp_path / "r.json")])
    assert result.exit_code == 0, result.output
    assert "exporting" not in result.output
    assert json.loads((tmp_path / "r.json").read_text())["backend"] == "onnx"
    a, b = laspy.read(tmp_path / "torch.laz"), laspy.read(tmp_path / "onnx.laz")
    assert (np.asarray(a.classification) == np.asarray(b.classification)).mean() >= 0.999


def test_run_segment_and_evaluate_take_the_backend(shipped_exports, tmp_path):
    onnx = str(shipped_exports["onnx"])
    result = runner.invoke(app, ["run", str(SAMPLE), "-o", str(tmp_path / "a.laz"), "-q", "segment", "--weights", onnx])
    assert result.exit_code == 0, result.output
    scores = {}
    for backend, weights in (("torch", []), ("onnx", ["--weights", onnx])):
        result = runner.invoke(app, ["evaluate", str(SAMPLE), "--json", "--source", "ign", "--backend", backend, *weights])
        assert result.exit_code == 0, result.output
        scores[backend] = json.loads(result.stdout)
    assert abs(scores["torch"]["miou"] - scores["onnx"]["miou"]) < 1e-3
    assert scores["torch"]["points"] == scores["onnx"]["points"] > 0


def test_benchmark_times_the_onnx_backend(shipped_exports):
    result = runner.invoke(app, ["benchmark", "--stage", "network", "--repeat", "1", "--json", "--weights",
                                 str(shipped_exports["onnx"])])
    assert result.exit_code == 0, result.output
    out = json.loads(result.stdout)
    assert out["backend"] == "onnx" and out["seconds"]["network"] > 0 and not out["compiled"]


def _one_line_error(result, *needles: str) -> None:
    assert result.exit_code == 2, result.output
    lines = [line for line in result.output.strip().splitlines() if line]
    assert len(lines) == 1, result.output
    for needle in needles:
        assert needle in lines[0], lines[0]


def hostile_onnx(tmp_path: Path) -> dict[str, Path]:
    """ONNX files that are not fgcloud exports: garbage, a valid graph without metadata, external weights."""
    import onnx
    from onnx import TensorProto, helper

    files = {}
    files["garbage"] = tmp_path / "garbage.onnx"
    files["garbage"].write_bytes(b"\x08\x07" + b"\xff" * 200)
    graph = helper.make_graph([helper.make_node("Identity", ["x"], ["logits"])], "g",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, [None, 5])],
                              [helper.make_tensor_value_info("logits", TensorProto.FLOAT, [None, 5])])
    files["plain"] = tmp_path / "plain.onnx"
    onnx.save_model(helper.make_model(graph), files["plain"])
    weight = TensorProto(name="w", data_type=TensorProto.FLOAT, dims=[5], data_location=TensorProto.EXTERNAL)
    weight.external_data.add(key="location", value="../../../../etc/passwd")  # a path traversal
    graph = helper.make_graph([helper.make_node("Mul", ["x", "w"], ["logits"])], "g",
                              [helper.make_tensor_value_info("x", TensorProto.FLOAT, [None, 5])],
                              [helper.make_tensor_value_info("logits", TensorProto.FLOAT, [None, 5])], [weight])
    model = helper.make_model(graph)
    model.metadata_props.add(key="fgcloud", value=json.dumps({"format": "fgcloud-fgnet-export-1"}))
    files["external"] = tmp_path / "external.onnx"
    files["external"].write_bytes(model.SerializeToString())
    return files


def test_hostile_or_foreign_onnx_files_get_one_line_errors(tmp_path):
    files = hostile_onnx(tmp_path)
    cases = {"garbage": "not a readable ONNX file", "plain": "not an fgcloud export",
             "external": "stored in external files"}
    for name, needle in cases.items():
        out = tmp_path / f"{name}.laz"
        result = runner.invoke(app, ["segment", str(SAMPLE), "-o", str(out), "--weights", str(files[name])])
        _one_line_error(result, str(files[name]), needle)
        assert not out.exists()
    result = runner.invoke(app, ["segment", str(SAMPLE), "-o", str(tmp_path / "x.laz"), "--weights",
                                 str(files["plain"]), "--backend", "torch"])
    _one_line_error(result, "runs on --backend onnx")


def test_export_refuses_what_it_should(shipped_exports, tmp_path):
    existing = tmp_path / "model.onnx"
    existing.write_bytes(b"keep")
    _one_line_error(runner.invoke(app, ["export", "-o", str(existing)]), "exists; use --force")
    assert existing.read_bytes() == b"keep"
    _one_line_error(runner.invoke(app, ["export", "-o", str(tmp_path / "model.laz")]), "named *.onnx")
    _one_line_error(runner.invoke(app, ["export", "--format", "torchscript", "-o", str(tmp_path / "m.onnx")]),
                    "named *.pt or *.ts")
    _one_line_error(runner.invoke(app, ["export", "-o", "-"]), "binary model file")
    _one_line_error(runner.invoke(app, ["export", "-o", str(tmp_path / "no" / "m.onnx")]), "does not exist")
    _one_line_error(runner.invoke(app, ["export", "-w", str(tmp_path / "missing.pt"), "-o", str(tmp_path / "m.onnx")]),
                    "no such weights file")
    _one_line_error(runner.invoke(app, ["export", "-w", str(shipped_exports["onnx"]), "-o", str(tmp_path / "m.onnx")]),
                    "already an ONNX export")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["model.onnx"]


def test_missing_onnxruntime_is_one_line(monkeypatch, tmp_path):
    import sys

    monkeypatch.setitem(sys.modules, "onnxruntime", None)  # import fails as when the extra is not installed
    result = runner.invoke(app, ["segment", str(SAMPLE), "-o", str(tmp_path / "x.laz"), "--backend", "onnx"])
    _one_line_error(result, "pip install 'fgcloud[onnx]'")
    assert not (tmp_path / "x.laz").exists()


def test_torchscript_export_through_the_cli(tmp_path):
    import torch

    result = runner.invoke(app, ["export", "--format", "torchscript", "-o", str(tmp_path / "m.ts")])
    assert result.exit_code == 0, result.output
    assert "torchscript" in result.output
    files = {"fgcloud.json": ""}
    torch.jit.load(str(tmp_path / "m.ts"), _extra_files=files)
    assert json.loads(files["fgcloud.json"])["class_map"]["names"][0] == "ground"
    assert (tmp_path / "m.ts").stat().st_mode & 0o044  # readable by others as any new file (umask), not 0600
    result = runner.invoke(app, ["segment", str(SAMPLE), "-o", str(tmp_path / "x.laz"), "--weights", str(tmp_path / "m.ts")])
    _one_line_error(result, "refused: a TorchScript archive")  # it holds code: never loaded by fgcloud
    assert not (tmp_path / "x.laz").exists()


def fake_export(path: Path, meta: dict, nodes: list, names: list[str] | None = None) -> Path:
    """A graph with an fgcloud export's metadata and inputs whose nodes turn ``features`` into ``logits``."""
    import onnx
    from onnx import TensorProto, helper

    names = names or meta["input_names"]
    inputs = [helper.make_tensor_value_info(n, TensorProto.FLOAT if i < 2 or n.startswith("xyz") else TensorProto.INT64,
                                            None) for i, n in enumerate(names)]
    graph = helper.make_graph(nodes, "g", inputs, [helper.make_tensor_value_info("logits", TensorProto.FLOAT, None)])
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 18)])
    model.metadata_props.add(key="fgcloud", value=json.dumps(meta))
    onnx.save_model(model, path)
    return path


def test_graphs_that_return_the_wrong_thing_are_one_line_errors(shipped_exports, tmp_path):
    """An .onnx with fgcloud's metadata but another graph: renamed inputs, one row of logits for every point,
    NaN logits, a graph that fails at run time. Each is refused; no output is written."""
    from onnx import helper

    from fgcloud.inference.backends import read_onnx

    _, meta = read_onnx(shipped_exports["onnx"])
    starts = helper.make_tensor("starts", 7, [1], [0])
    ends = helper.make_tensor("ends", 7, [1], [5])
    axes = helper.make_tensor("axes", 7, [1], [1])
    five = [helper.make_node("Constant", [], ["s"], value=starts), helper.make_node("Constant", [], ["e"], value=ends),
            helper.make_node("Constant", [], ["a"], value=axes), helper.make_node("Slice", ["features", "s", "e", "a"], ["f5"])]
    cases = {
        "renamed": (five + [helper.make_node("Identity", ["f5"], ["logits"])],
                    ["feats" if n == "features" else n for n in meta["input_names"]], "inputs and outputs are not those"),
        "one_row": (five + [helper.make_node("Constant", [], ["a0"], value=helper.make_tensor("a0", 7, [1], [0])),
                            helper.make_node("ReduceMean", ["f5", "a0"], ["logits"], keepdims=1)], None,
                    "(1, 5) logits for a tile of 60653 points"),
        "nan": (five + [helper.make_node("Sub", ["f5", "f5"], ["z"]), helper.make_node("Div", ["z", "z"], ["logits"])],
                None, "non-finite logits"),
        "fails": ([helper.make_node("Reshape", ["features", "up_0"], ["logits"])], None, "the graph failed on a tile"),
    }
    for name, (nodes, names, needle) in cases.items():
        if name == "renamed":
            nodes = [helper.make_node("Slice", ["feats", "s", "e", "a"], ["f5"]) if n.op_type == "Slice" else n
                     for n in nodes]
        path = fake_export(tmp_path / f"{name}.onnx", meta, nodes, names)
        out = tmp_path / f"{name}.laz"
        _one_line_error(runner.invoke(app, ["segment", str(SAMPLE), "-o", str(out), "--weights", str(path)]), needle)
        assert not out.exists()
    good = fake_export(tmp_path / "good.onnx", meta, five + [helper.make_node("Identity", ["f5"], ["logits"])])
    segment([str(SAMPLE), "-o", str(tmp_path / "good.laz"), "--weights", str(good)])  # the checks let a fitting graph run


def test_external_tensors_are_refused_wherever_they_hide(shipped_exports, tmp_path):
    """External data in a sparse initializer or inside an If branch (onnxruntime would read the file)."""
    from onnx import TensorProto, helper

    from fgcloud.inference.backends import read_onnx

    _, meta = read_onnx(shipped_exports["onnx"])
    (tmp_path / "secret.bin").write_bytes(b"A" * 64)

    def external(name: str) -> TensorProto:
        t = TensorProto(name=name, data_type=TensorProto.FLOAT, dims=[5], data_location=TensorProto.EXTERNAL)
        t.external_data.add(key="location", value="secret.bin")
        return t

    const = helper.make_node("Constant", [], ["c"], value=external("c"))
    branch = helper.make_graph([const], "then", [], [helper.make_tensor_value_info("c", TensorProto.FLOAT, None)])
    cond = helper.make_tensor("cond", TensorProto.BOOL, [], [True])
    nodes = [helper.make_node("Constant", [], ["b"], value=cond),
             helper.make_node("If", ["b"], ["logits"], then_branch=branch, else_branch=branch)]
    in_if = fake_export(tmp_path / "if.onnx", meta, nodes)
    sparse = fake_export(tmp_path / "sparse.onnx", meta, [helper.make_node("Identity", ["features"], ["logits"])])
    import onnx

    model = onnx.load(str(sparse))
    model.graph.sparse_initializer.add().CopyFrom(helper.make_sparse_tensor(
        external("v"), helper.make_tensor("i", TensorProto.INT64, [5], [0, 1, 2, 3, 4]), [5]))
    onnx.save_model(model, sparse)
    for path in (in_if, sparse):
        result = runner.invoke(app, ["segment", str(SAMPLE), "-o", str(tmp_path / "x.laz"), "--weights", str(path)])
        _one_line_error(result, str(path), "stored in external files")
    assert not (tmp_path / "x.laz").exists()
