"""torch_reader: checkpoints written by real torch read back bit-exactly, without torch, and safely."""

import argparse
import collections
import io
import os
import pickle
import tarfile
import zipfile

import ml_dtypes
import numpy as np
import pytest
from onepose_jax.nets.torch_reader import (
    TorchCheckpointError,
    UnknownObject,
    load_torch_checkpoint,
    read_state_dict,
    read_torch_file,
)

FIXTURES = ["loftr_small", "sfmloftr_small", "onepose_small"]


def fixture_state_dict(parity_dir, name):
    z = np.load(parity_dir / f"{name}_weights.npz")
    return {k[3:]: z[k] for k in z.files if k.startswith("sd/")}


def assert_same(got: dict, want: dict):
    assert list(got) == list(want)
    for k, v in want.items():
        assert got[k].dtype == v.dtype, k
        assert got[k].shape == v.shape, k
        assert np.array_equal(got[k], v), k


@pytest.mark.parametrize("name", FIXTURES)
@pytest.mark.parametrize("layout", ["plain", "lightning_prefixed", "legacy_lightning"])
def test_fixture_state_dicts_round_trip(parity_dir, tmp_path, name, layout):
    torch = pytest.importorskip("torch")
    sd = fixture_state_dict(parity_dir, name)
    tsd = collections.OrderedDict((k, torch.from_numpy(v.copy())) for k, v in sd.items())
    want = sd
    if layout == "plain":
        obj = tsd
    else:
        tsd = collections.OrderedDict(("matcher." + k, v) for k, v in tsd.items())
        want = {"matcher." + k: v for k, v in sd.items()}
        obj = {"epoch": 29, "global_step": 1234, "pytorch-lightning_version": "1.5.10", "state_dict": tsd,
               "hyper_parameters": {"lr": 1e-3, "args": argparse.Namespace(batch=4)},
               "optimizer_states": [{"state": {0: {"exp_avg": torch.ones(3)}}, "param_groups": [{"lr": 0.1}]}],
               "lr_schedulers": [{"milestones": [3, 6]}]}
    path = tmp_path / "model.ckpt"
    torch.save(obj, path, _use_new_zipfile_serialization=not layout.startswith("legacy"))
    ckpt = load_torch_checkpoint(path)
    assert ckpt.format == ("legacy" if layout.startswith("legacy") else "zip")
    assert ckpt.container == ("state_dict" if layout == "plain" else "lightning")
    assert_same(ckpt.state_dict, want)
    assert ckpt.state_dict["backbone.bn1.num_batches_tracked" if layout == "plain"
                           else "matcher.backbone.bn1.num_batches_tracked"].dtype == np.int64
    if layout != "plain":
        assert ckpt.extras["epoch"] == 29
        hp = ckpt.extras["hyper_parameters"]
        assert hp["lr"] == 1e-3 and isinstance(hp["args"], UnknownObject)
        assert (hp["args"].module, hp["args"].name) == ("argparse", "Namespace")


def _views(torch):
    base = torch.arange(60, dtype=torch.float32).reshape(5, 12) * 0.37
    return collections.OrderedDict(
        transposed=base.t(),
        sliced=base[1:4, 2:11:3],
        offset_row=base[3],
        shared=base,
        expanded=torch.tensor([1.5, -2.0]).expand(3, 2),
        permuted=torch.randn(2, 3, 4, generator=torch.Generator().manual_seed(0)).permute(2, 0, 1),
        double=torch.linspace(-1, 1, 7, dtype=torch.float64),
        half=torch.tensor([0.1, 65504.0, -3.25], dtype=torch.float16),
        bfloat16=torch.tensor([0.1, 3.0e38, -2.5], dtype=torch.bfloat16),
        long=torch.tensor([2**62, -5, 7], dtype=torch.int64),
        int=torch.tensor([[2**30, -1]], dtype=torch.int32),
        short=torch.tensor([-32768, 12], dtype=torch.int16),
        char=torch.tensor([-128, 127], dtype=torch.int8),
        byte=torch.tensor([0, 255], dtype=torch.uint8),
        bool=torch.tensor([True, False, True]),
        scalar=torch.tensor(42),
        empty=torch.zeros(0, 4),
    )


def _numpy_of(t):
    if str(t.dtype) == "torch.bfloat16":
        # numpy has no bfloat16: compare bit patterns through int16
        return t.contiguous().view(dtype=__import__("torch").int16).numpy().view(ml_dtypes.bfloat16)
    return t.contiguous().numpy()


@pytest.mark.parametrize("zip_format", [True, False])
def test_views_dtypes_and_shared_storage(tmp_path, zip_format):
    torch = pytest.importorskip("torch")
    tensors = _views(torch)
    path = tmp_path / "views.pth"
    torch.save(tensors, path, _use_new_zipfile_serialization=zip_format)
    got = read_state_dict(path)
    assert_same(got, {k: _numpy_of(t) for k, t in tensors.items()})
    assert got["bfloat16"].dtype == np.dtype(ml_dtypes.bfloat16)
    # arrays own their memory and are independent copies even where torch shared one storage
    got["shared"][0, 0] = -1.0
    assert got["transposed"][0, 0] == 0.0 and got["shared"].flags.c_contiguous


def test_real_module_state_dict(tmp_path):
    torch = pytest.importorskip("torch")
    net = torch.nn.Sequential(torch.nn.Conv2d(2, 3, 3, bias=False), torch.nn.BatchNorm2d(3), torch.nn.ReLU(),
                              torch.nn.Linear(4, 5))
    net.train()
    net(torch.randn(2, 2, 6, 6))  # a training step so num_batches_tracked and running stats change
    sd = net.state_dict()
    path = tmp_path / "net.pth"
    torch.save(sd, path)
    got = read_state_dict(path)
    assert_same(got, {k: v.numpy() for k, v in sd.items()})
    assert got["1.num_batches_tracked"].shape == () and got["1.num_batches_tracked"].dtype == np.int64
    assert got["1.num_batches_tracked"] == 1


def _rewrite_zip(src, dst, rename=None, edit=None):
    with zipfile.ZipFile(src) as zin, zipfile.ZipFile(dst, "w") as zout:
        for info in zin.infolist():
            data = zin.read(info.filename)
            name = rename(info.filename) if rename else info.filename
            if edit:
                data = edit(name, data)
            if data is not None:
                zout.writestr(name, data)


def test_any_archive_prefix(tmp_path):
    torch = pytest.importorskip("torch")
    sd = {"a.weight": torch.randn(3, 2), "a.bias": torch.randn(3)}
    torch.save(sd, tmp_path / "orig.pth")
    _rewrite_zip(tmp_path / "orig.pth", tmp_path / "renamed.pth",
                 rename=lambda n: "outdoor_ds/" + n.split("/", 1)[1])
    assert_same(read_state_dict(tmp_path / "renamed.pth"), {k: v.numpy() for k, v in sd.items()})


def test_big_endian_storages(tmp_path):
    torch = pytest.importorskip("torch")
    sd = {"w": torch.randn(4, 3).t(), "n": torch.tensor([5, -6], dtype=torch.int64)}
    torch.save(sd, tmp_path / "le.pth")
    itemsize = {"0": 4, "1": 8}

    def to_big(name, data):
        if name.endswith("/byteorder"):
            return b"big"
        if "/data/" in name:
            key = name.rsplit("/", 1)[1]
            return np.frombuffer(data, dtype=f"<u{itemsize[key]}").astype(f">u{itemsize[key]}").tobytes()
        return data

    _rewrite_zip(tmp_path / "le.pth", tmp_path / "be.pth", edit=to_big)
    got = read_state_dict(tmp_path / "be.pth")
    assert np.array_equal(got["w"], sd["w"].numpy()) and np.array_equal(got["n"], sd["n"].numpy())


class _Evil:
    def __reduce__(self):
        return (os.system, ("touch " + str(_Evil.marker),))


def test_untrusted_globals_never_run(tmp_path):
    _Evil.marker = tmp_path / "pwned"
    payload = pickle.dumps({"state_dict": {"x": _Evil()}, "other": _Evil()}, protocol=2)
    with zipfile.ZipFile(tmp_path / "evil.ckpt", "w") as zf:
        zf.writestr("archive/data.pkl", payload)
        zf.writestr("archive/version", "3\n")
    obj, fmt = read_torch_file(tmp_path / "evil.ckpt")
    assert fmt == "zip" and not _Evil.marker.exists()
    assert isinstance(obj["other"], UnknownObject) and obj["other"].name == "system"
    assert obj["other"].args == ("touch " + str(_Evil.marker),)
    with pytest.raises(TorchCheckpointError, match="not tensors"):
        load_torch_checkpoint(tmp_path / "evil.ckpt")
    assert not _Evil.marker.exists()


def test_bad_files_name_the_file(tmp_path):
    missing = tmp_path / "nope.ckpt"
    with pytest.raises(TorchCheckpointError, match="nope.ckpt: no such file"):
        read_state_dict(missing)
    text = tmp_path / "notes.ckpt"
    text.write_text("hello")
    with pytest.raises(TorchCheckpointError, match="notes.ckpt: not a PyTorch checkpoint"):
        read_state_dict(text)
    with zipfile.ZipFile(tmp_path / "other.zip", "w") as zf:
        zf.writestr("readme.txt", "x")
    with pytest.raises(TorchCheckpointError, match=r"other.zip: zip archive without"):
        read_state_dict(tmp_path / "other.zip")
    with tarfile.open(tmp_path / "old.tar", "w") as tf:
        tf.add(text, arcname="sys_info")
    with pytest.raises(TorchCheckpointError, match="old.tar: tar-format checkpoint of torch < 0.4"):
        read_state_dict(tmp_path / "old.tar")
    junk = tmp_path / "junk.pth"
    junk.write_bytes(b"\x80\x02" + b"\xff" * 20)
    with pytest.raises(TorchCheckpointError, match="junk.pth"):
        read_state_dict(junk)


def test_truncated_and_missing_storages(tmp_path):
    torch = pytest.importorskip("torch")
    torch.save({"w": torch.randn(8, 8)}, tmp_path / "ok.pth")
    _rewrite_zip(tmp_path / "ok.pth", tmp_path / "short.pth",
                 edit=lambda n, d: d[:40] if n.endswith("/data/0") else d)
    with pytest.raises(TorchCheckpointError, match=r"short.pth: storage .*data/0.* has 40 bytes, expected 256"):
        read_state_dict(tmp_path / "short.pth")
    _rewrite_zip(tmp_path / "ok.pth", tmp_path / "gone.pth", edit=lambda n, d: None if n.endswith("/data/0") else d)
    with pytest.raises(TorchCheckpointError, match=r"gone.pth: storage .*data/0.* is missing"):
        read_state_dict(tmp_path / "gone.pth")
    torch.save({"w": torch.randn(8, 8)}, tmp_path / "legacy.pth", _use_new_zipfile_serialization=False)
    data = (tmp_path / "legacy.pth").read_bytes()
    (tmp_path / "legacy_cut.pth").write_bytes(data[:-10])
    with pytest.raises(TorchCheckpointError, match="legacy_cut.pth: truncated legacy file"):
        read_state_dict(tmp_path / "legacy_cut.pth")


def test_non_state_dict_contents(tmp_path):
    torch = pytest.importorskip("torch")
    torch.save({"epoch": 3, "note": "no weights"}, tmp_path / "meta.ckpt")
    with pytest.raises(TorchCheckpointError, match=r"meta.ckpt: no state_dict found .*'epoch'"):
        load_torch_checkpoint(tmp_path / "meta.ckpt")
    torch.save([torch.ones(2)], tmp_path / "list.pth")
    with pytest.raises(TorchCheckpointError, match="list.pth: holds a list"):
        load_torch_checkpoint(tmp_path / "list.pth")
    buf = io.BytesIO()
    torch.save(torch.ones(2), buf)
    (tmp_path / "tensor.pth").write_bytes(buf.getvalue())
    obj, _ = read_torch_file(tmp_path / "tensor.pth")
    assert np.array_equal(obj, np.ones(2, np.float32))


class _Config(dict):
    """A dict subclass, like yacs CfgNode / Lightning AttributeDict in a checkpoint's hyper-parameters."""


class _Steps(list):
    pass


@pytest.mark.parametrize("protocol", [0, 2])
def test_unresolved_containers_keep_their_contents(tmp_path, protocol):
    cfg = _Config(lr=0.1, nested=_Config(depth=3))
    cfg.frozen = True
    payload = pickle.dumps({"hyper_parameters": cfg, "steps": _Steps([1, 2]), "state_dict": {}}, protocol=protocol)
    with zipfile.ZipFile(tmp_path / "hp.ckpt", "w") as zf:
        zf.writestr("archive/data.pkl", payload)
    obj, _ = read_torch_file(tmp_path / "hp.ckpt")
    hp = obj["hyper_parameters"]
    assert isinstance(hp, UnknownObject) and hp.name == "_Config"
    contents = hp.items or (hp.args[-1] if hp.args else {})
    assert contents["lr"] == 0.1 and isinstance(contents["nested"], UnknownObject)
    assert obj["steps"].list_items == [1, 2] or obj["steps"].args[-1] == [1, 2]


class _Global:
    """Stands for a global (module, name) when hand-writing a pickle."""

    def __init__(self, module, name):
        self.module, self.name = module, name


class _Call:
    """Pickles as REDUCE of `func` on `args`."""

    def __init__(self, func, args):
        self.func, self.args = func, args


class _HandPickler(pickle._Pickler):
    """Pure-python pickler that writes _Global / _Call as GLOBAL / REDUCE and storage ids as persistent ids."""

    dispatch = dict(pickle._Pickler.dispatch)

    def _save_global(self, obj):
        self.write(pickle.GLOBAL + f"{obj.module}\n{obj.name}\n".encode())

    def _save_call(self, obj):
        self.save(obj.func)
        self.save(obj.args)
        self.write(pickle.REDUCE)

    dispatch[_Global] = _save_global
    dispatch[_Call] = _save_call

    def persistent_id(self, obj):
        return obj[1] if isinstance(obj, tuple) and len(obj) == 2 and obj[0] == "__pid__" else None


def _hand_pickle(obj) -> bytes:
    buf = io.BytesIO()
    _HandPickler(buf, protocol=2).dump(obj)
    return buf.getvalue()


def test_legacy_storage_views(tmp_path):
    # torch < 1.6 could save a storage view: persistent id (..., root numel, (view key, offset, size)).
    root = np.arange(12, dtype=np.float32) * 1.5
    rebuild = _Global("torch._utils", "_rebuild_tensor_v2")
    fstore = _Global("torch", "FloatStorage")
    ordered = _Call(_Global("collections", "OrderedDict"), ())
    view = ("__pid__", ("storage", fstore, "140", "cpu", 12, ("141", 2, 6)))
    whole = ("__pid__", ("storage", fstore, "140", "cpu", 12, None))
    sd = {"view": _Call(rebuild, (view, 1, (2, 2), (2, 1), False, ordered)),
          "whole": _Call(rebuild, (whole, 0, (3, 4), (1, 3), False, ordered))}
    data = b"".join([pickle.dumps(0x1950A86A20F9469CFC6C, protocol=2), pickle.dumps(1001, protocol=2),
                     pickle.dumps({"protocol_version": 1001, "little_endian": True,
                                   "type_sizes": {"short": 2, "int": 4, "long": 8}}, protocol=2),
                     _hand_pickle(sd), pickle.dumps(["140"], protocol=2),
                     (12).to_bytes(8, "little"), root.tobytes()])
    (tmp_path / "old.pth").write_bytes(data)
    ckpt = load_torch_checkpoint(tmp_path / "old.pth")
    assert ckpt.format == "legacy"
    np.testing.assert_array_equal(ckpt.state_dict["view"], root[2:8][[1, 2, 3, 4]].reshape(2, 2))
    np.testing.assert_array_equal(ckpt.state_dict["whole"], root.reshape(4, 3).T)
    bad = {"t": _Call(rebuild, (view, 4, (2, 2), (2, 1), False, ordered))}  # reaches past the 6-element view
    (tmp_path / "oob.pth").write_bytes(data.replace(_hand_pickle(sd), _hand_pickle(bad)))
    with pytest.raises(TorchCheckpointError, match="oob.pth: corrupt .*reaches element 7.* holds 6 elements"):
        load_torch_checkpoint(tmp_path / "oob.pth")
