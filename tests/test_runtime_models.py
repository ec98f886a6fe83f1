"""The model layer (runtime/models.py), the atomic folder writer (runtime/files.py) and the one
cache's memo (runtime/cache.py): real folders written and read back, real concurrent processes."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest

from facegraph.runtime import (InputError, Node, Param, RunContext, hookimpl, load_environment,
                               run_node, value)
from facegraph.runtime.batch import BatchScheduler
from facegraph.runtime.errors import GraphError
from facegraph.runtime.cache import memo
from facegraph.runtime.graphfile import load_graph_doc
from facegraph.runtime.models import (LoadModel, ModelFolder, SaveModel, manifest_checksum,
                                      read_model, write_model)
from facegraph.runtime.paths import cache_root, project_root
from facegraph.runtime.validate import build_graph


class Toy(ModelFolder):
    """A small model kind for the tests: one array, two fields, one extra file."""

    model_kind = "toy"
    format_version = 2

    def __init__(self, scale=1.0):
        self.scale = scale

    def save(self, folder):
        return write_model(folder, self.model_kind, self.format_version,
                           arrays={"w": self.w_}, fields={"scale": self.scale,
                                                          "levels": [{"size": [4, 5]}]},
                           files=lambda tmp: (tmp / "notes.txt").write_text("hello"))

    @classmethod
    def load(cls, folder):
        m = read_model(folder, cls.model_kind, cls.format_version)
        self = cls(scale=m.field("scale", float))
        self.w_ = m.array("w", ndim=2)
        self.size_ = m.field("levels[0].size", list)
        self.notes_ = m.file_bytes("notes.txt").decode()
        return self


def _toy(folder, scale=1.5):
    t = Toy(scale)
    t.w_ = np.arange(12.0).reshape(3, 4)
    t.save(folder)
    return t


def test_round_trip_covers_every_file_and_field(tmp_path):
    _toy(tmp_path / "m")
    back = Toy.load(tmp_path / "m")
    assert back.scale == 1.5 and back.size_ == [4, 5] and back.notes_ == "hello"
    np.testing.assert_array_equal(back.w_, np.arange(12.0).reshape(3, 4))
    m = json.loads((tmp_path / "m" / "manifest.json").read_text())
    assert set(m["files"]) == {"arrays.npz", "notes.txt"}
    assert m["kind"] == "toy" and m["format_version"] == 2 and m["facegraph_model"] == 1
    assert m["checksum"] == manifest_checksum(m)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m"]  # no temporary folder left


def _edit(folder, fn, rechecksum=True):
    """Edit the manifest by hand; with ``rechecksum`` the checksum is made to match again
    (a hand-made manifest that is malformed in another way)."""
    p = Path(folder) / "manifest.json"
    m = json.loads(p.read_text())
    fn(m)
    if rechecksum and isinstance(m, dict):
        m["checksum"] = manifest_checksum(m)
    p.write_text(json.dumps(m))


def _set(key, v):
    return lambda m: m.__setitem__(key, v)


def _drop(key):
    return lambda m: m.pop(key)


@pytest.mark.parametrize("edit, rechecksum, words", [
    (_set("format_version", "1"), True, ["manifest.json", "'format_version'", "integer",
                                          "string"]),
    (_set("format_version", 3), True, ["'format_version'", "newer", "(2)"]),
    (_set("format_version", 0), True, ["'format_version'", "older", "rebuild"]),
    (_set("kind", "aam"), True, ["'kind'", "'aam'", "expected a 'toy'"]),
    (_drop("kind"), True, ["field 'kind' is missing"]),
    (_drop("fields"), True, ["field 'fields' is missing"]),
    (_drop("files"), True, ["field 'files' is missing"]),
    (_drop("checksum"), False, ["field 'checksum' is missing"]),
    (_set("fields", []), True, ["field 'fields' must be an object", "a list"]),
    (_set("facegraph_model", 9), True, ["'facegraph_model'", "newer"]),
    (lambda m: m["fields"].__setitem__("scale", 2.0), False, ["checksum mismatch",
                                                              "manifest.json"]),
    (lambda m: m["fields"]["levels"][0].__setitem__("size", [9, 9]), False,
     ["checksum mismatch"]),
    (lambda m: m["files"]["arrays.npz"].__setitem__("sha256", "0" * 64), False,
     ["checksum mismatch"]),
    (lambda m: m["files"].__setitem__("../evil", {"sha256": "0"}), True,
     ["'files.../evil'", "relative"]),
    (lambda m: m["files"].__setitem__("extra.bin", {"sha256": "0"}), True,
     ["extra.bin", "missing"]),
    (lambda m: m["fields"].__setitem__("scale", "big"), True,
     ["field 'fields.scale' must be a number", "'big'"]),
    (lambda m: m["fields"].pop("levels"), True, ["field 'fields.levels' is missing"]),
    (lambda m: m["fields"]["levels"].clear(), True, ["field 'fields.levels[0]' is missing"]),
])
def test_malformed_manifest_names_file_and_field(tmp_path, edit, rechecksum, words):
    _toy(tmp_path / "m")
    _edit(tmp_path / "m", edit, rechecksum)
    with pytest.raises(InputError) as info:
        Toy.load(tmp_path / "m")
    msg = str(info.value)
    assert str(tmp_path / "m") in msg
    for w in words:
        assert w in msg, msg


def test_bad_files_are_named(tmp_path):
    with pytest.raises(InputError, match="no model folder"):
        Toy.load(tmp_path / "nothing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(InputError, match=r"empty.manifest\.json: missing"):
        Toy.load(tmp_path / "empty")
    _toy(tmp_path / "m")
    (tmp_path / "m" / "manifest.json").write_text("{not json")
    with pytest.raises(InputError, match="not valid JSON"):
        Toy.load(tmp_path / "m")
    (tmp_path / "m" / "manifest.json").write_text("[1, 2]")
    with pytest.raises(InputError, match="expected a JSON object, got a list"):
        Toy.load(tmp_path / "m")
    _toy(tmp_path / "m")
    with open(tmp_path / "m" / "notes.txt", "a") as f:
        f.write("!")
    with pytest.raises(InputError, match=r"notes\.txt: checksum mismatch"):
        Toy.load(tmp_path / "m")
    _toy(tmp_path / "m")
    (tmp_path / "m" / "arrays.npz").unlink()
    with pytest.raises(InputError, match=r"arrays\.npz: listed in manifest\.json but missing"):
        Toy.load(tmp_path / "m")
    (tmp_path / "old").mkdir()  # a folder in the layout before this model layer
    (tmp_path / "old" / "manifest.json").write_text('{"format": "facegraph.aam", "arrays": {}}')
    with pytest.raises(InputError, match="older facegraph layout; rebuild"):
        Toy.load(tmp_path / "old")


def test_array_and_field_checks(tmp_path):
    write_model(tmp_path / "m", "toy", 2, arrays={"v": np.zeros(3)}, fields={"n": 3})
    m = read_model(tmp_path / "m", "toy", 2)
    with pytest.raises(InputError, match=r"arrays\.npz: array 'v' has 1 dimensions"):
        m.array("v", ndim=2)
    with pytest.raises(InputError, match=r"arrays\.npz: array 'w' is missing"):
        m.array("w")
    with pytest.raises(InputError, match=r"field 'fields.n' must be a string, got an integer"):
        m.field("n", str)
    assert m.field("absent", int, default=7) == 7
    with pytest.raises(InputError, match="Python objects"):
        write_model(tmp_path / "bad", "toy", 2, arrays={"o": np.array([{}], dtype=object)})
    assert not (tmp_path / "bad").exists()


def test_failed_write_leaves_the_old_folder(tmp_path):
    _toy(tmp_path / "m", scale=1.0)

    def boom(tmp):
        (tmp / "half.bin").write_bytes(b"x")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        write_model(tmp_path / "m", "toy", 2, files=boom)
    assert Toy.load(tmp_path / "m").scale == 1.0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m"]


_WRITER = textwrap.dedent("""
    import sys, numpy as np
    from facegraph.runtime.models import write_model
    folder, who, n = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    failed = 0
    for i in range(n):
        try:
            write_model(folder, "toy", 1, arrays={"v": np.full(64, who * 1000 + i)},
                        fields={"who": who, "i": i})
        except Exception as exc:
            failed += 1
            print(type(exc).__name__, exc, file=sys.stderr)
    print(failed)
""")

_READER = textwrap.dedent("""
    import sys, time
    from facegraph.runtime.models import read_model
    folder, seconds = sys.argv[1], float(sys.argv[2])
    reads = bad = 0
    end = time.time() + seconds
    while time.time() < end:
        try:
            m = read_model(folder, "toy", 1)
            assert int(m.arrays["v"][0]) == m.fields["who"] * 1000 + m.fields["i"]
            reads += 1
        except Exception as exc:
            bad += 1
            print(type(exc).__name__, exc, file=sys.stderr)
    print(reads, bad)
""")


def test_concurrent_writers_lose_nothing_and_readers_never_see_a_gap(tmp_path):
    folder = tmp_path / "shared"
    write_model(folder, "toy", 1, arrays={"v": np.full(64, 0)}, fields={"who": 0, "i": 0})
    n_writers, n_writes = 3, 200  # 600 writes, as in the issue
    writers = [subprocess.Popen([sys.executable, "-c", _WRITER, str(folder), str(w + 1),
                                 str(n_writes)], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True) for w in range(n_writers)]
    reader = subprocess.Popen([sys.executable, "-c", _READER, str(folder), "4"],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        outs = [w.communicate(timeout=240) for w in writers]
        rout, rerr = reader.communicate(timeout=240)
    finally:
        for p in writers + [reader]:
            if p.poll() is None:
                p.kill()
                p.wait()
    for out, err in outs:
        assert out.strip() == "0", f"lost writes: {out} {err[-2000:]}"
    reads, bad = map(int, rout.split())
    assert bad == 0 and reads > 0, rerr[-2000:]
    last = read_model(folder, "toy", 1)
    assert last.fields["i"] == n_writes - 1  # the folder holds some writer's last write
    assert sorted(p.name for p in tmp_path.iterdir()) == ["shared"]


def test_memo_computes_once_and_recomputes_a_damaged_entry(tmp_path):
    calls = []

    def compute():
        calls.append(1)
        return {"a": np.arange(5), "n": len(calls)}

    key = {"what": "test", "v": 1}
    first = memo(key, compute, root=tmp_path)
    again = memo(key, compute, root=tmp_path)
    assert len(calls) == 1 and again["n"] == 1
    np.testing.assert_array_equal(again["a"], np.arange(5))
    memo({"what": "test", "v": 2}, compute, root=tmp_path)
    assert len(calls) == 2
    for f in (tmp_path / "memo").rglob("value.json"):
        f.write_text("{broken")
    assert memo(key, compute, root=tmp_path)["n"] == 3
    assert first["n"] == 1


def test_ctx_memo_uses_the_runs_cache_and_model_codecs(tmp_path):
    ctx = RunContext(node_id="n", cache_root=str(tmp_path / "c"))

    def build():
        return _toy(tmp_path / "built")

    got = ctx.memo({"what": "toy", "v": 1}, build, save=lambda m, f: m.save(f), load=Toy.load)
    back = ctx.memo({"what": "toy", "v": 1}, lambda: pytest.fail("recomputed"),
                    save=lambda m, f: m.save(f), load=Toy.load)
    assert isinstance(back, Toy) and back.scale == got.scale
    assert list((tmp_path / "c" / "memo").rglob("manifest.json"))


def test_cache_root_default_is_the_users_cache_folder(monkeypatch, tmp_path):
    monkeypatch.delenv("FACEGRAPH_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert cache_root() == tmp_path / "xdg" / "facegraph"
    monkeypatch.setenv("XDG_CACHE_HOME", "relative/not/allowed")
    assert cache_root() == Path.home() / ".cache" / "facegraph"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert cache_root() == Path.home() / ".cache" / "facegraph"
    assert project_root() not in cache_root().parents
    monkeypatch.setenv("FACEGRAPH_CACHE", str(tmp_path / "env"))
    assert cache_root() == tmp_path / "env"
    assert cache_root(tmp_path / "flag") == tmp_path / "flag"


class LoadToy(LoadModel):
    """Load a toy model."""
    type_name = "test.load_toy"
    model_class = Toy
    outputs = {"toy": value("Any", "the model")}


class SaveToy(SaveModel):
    """Save a toy model."""
    type_name = "test.save_toy"
    inputs = {"toy": value("Any", "the model")}


def test_generic_load_and_save_nodes(tmp_path):
    t = _toy(tmp_path / "a")
    out = run_node(SaveToy, {"path": str(tmp_path / "b")}, {"toy": t})
    assert out["path"] == str(tmp_path / "b")
    back = run_node(LoadToy, {"path": str(tmp_path / "b")})["toy"]
    np.testing.assert_array_equal(back.w_, t.w_)
    with pytest.raises(InputError, match="no model to save"):
        run_node(SaveToy, {"path": str(tmp_path / "c")}, {"toy": None})
    with pytest.raises(InputError, match="no model folder"):
        run_node(LoadToy, {"path": str(tmp_path / "missing")})


class MemoNode(Node):  # computes its value once through ctx.memo
    """Outputs ``n * 2``, kept in the run's cache."""
    type_name = "test.memo_double"
    outputs = {"y": value("Json", "n * 2")}
    params = {"n": Param(int, 3, doc="input")}
    calls = []

    def finish(self):
        def compute():
            MemoNode.calls.append(self.p["n"])
            return {"y": self.p["n"] * 2}
        return {"y": self.ctx.memo({"what": "test.memo_double", "n": self.p["n"]}, compute)["y"]}


def test_scheduler_runs_memo_in_the_cache_it_was_given(tmp_path, monkeypatch):
    class Plugin:
        @hookimpl
        def facegraph_register_nodes(self, registry):
            registry.add(MemoNode)

    monkeypatch.setenv("FACEGRAPH_CACHE", str(tmp_path / "env_cache"))  # not this one
    env = load_environment(extra_plugins=[("memo", Plugin())], use_entry_points=False)
    doc = {"facegraph": 1, "name": "memo", "nodes": {"m": {"type": "test.memo_double"}}}
    for _ in range(2):  # the second run: the node runs again (no output cache), memo hits
        res = BatchScheduler(env, cache_dir=tmp_path / "flag_cache", use_cache=False).run(
            build_graph(load_graph_doc(doc), env))
        assert res.values[("m", "y")] == 6
    assert MemoNode.calls == [3]
    assert list((tmp_path / "flag_cache" / "memo").rglob("key.json"))
    assert not (tmp_path / "env_cache").exists()


def _load_save_graph(folder, kind, out):
    return {"facegraph": 1, "nodes": {
        "load": {"type": "model.load", "params": {"path": str(folder), "kind": kind}},
        "save": {"type": "aam.save", "in": {"aam": "load.model"}, "params": {"path": str(out)}}}}


def test_model_load_reads_any_kind_typed_by_its_kind(grid_aam_folder, tmp_path):
    """model.load on a real AAM folder: its output is an AAMModel (so aam.save takes it), the
    batch cache keeps it with the AAM codec, and a folder of another kind is refused naming
    the file and both kinds."""
    from facegraph.nodes.aam import AAM
    from facegraph.runtime import default_environment
    env = default_environment()
    g = build_graph(load_graph_doc(_load_save_graph(grid_aam_folder, "aam", tmp_path / "copy")),
                    env)
    first = BatchScheduler(env, cache_dir=tmp_path / "cache").run(g)
    assert first.executed == ["load", "save"]
    copy = AAM.load(tmp_path / "copy")
    np.testing.assert_array_equal(copy.shape_modes, AAM.load(grid_aam_folder).shape_modes)
    again = BatchScheduler(env, cache_dir=tmp_path / "cache").run(g)
    assert "load" not in again.executed   # cached as an AAM model folder
    entry = next((tmp_path / "cache").rglob("model/manifest.json"))
    assert json.loads(entry.read_text())["kind"] == "aam"
    # typed by kind: a voice network cannot feed aam.save
    with pytest.raises(GraphError, match="load.model produces VoiceNetwork but save.aam takes "
                                         "AAMModel"):
        build_graph(load_graph_doc(_load_save_graph(grid_aam_folder, "voice_network",
                                                    tmp_path / "x")), env)
    # the folder must hold the kind
    from facegraph.runtime.models import LoadAnyModel
    with pytest.raises(InputError, match=r"manifest.json.*'aam'.*unit_index|unit_index.*'aam'"):
        run_node(LoadAnyModel, {"path": str(grid_aam_folder), "kind": "unit_index"})
    with pytest.raises(InputError, match="unknown model kind 'nope'; known: .*aam"):
        run_node(LoadAnyModel, {"path": str(grid_aam_folder), "kind": "nope"})


def test_model_save_writes_any_model(grid_aam_folder, tmp_path):
    from facegraph.nodes.aam import AAM
    from facegraph.runtime.models import LoadAnyModel, SaveAnyModel
    aam = run_node(LoadAnyModel, {"path": str(grid_aam_folder), "kind": "aam"})["model"]
    out = run_node(SaveAnyModel, {"path": str(tmp_path / "m")}, {"model": aam})
    assert out["path"] == str(tmp_path / "m")
    assert AAM.load(tmp_path / "m").n_params == aam.n_params
