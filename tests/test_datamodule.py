"""SceneWindowDataModule: windows in time order, seeded scene order, DDP shards, whole validation scenes."""

import lightning
import pytest
import torch

from nebp_lightning.data.datamodule import SceneWindow, SceneWindowDataModule, SceneWindowDataset, assign_scenes
from test_nuscenes_loader import SMALL, synthetic_root  # noqa: F401 (shared generated data root)


class _StubSource:
    """Scenes of the given lengths; a frame is just (scene, index)."""

    def __init__(self, lengths):
        self.scene_tokens = [f"scene{k}" for k in range(len(lengths))]
        self._lengths = dict(zip(self.scene_tokens, lengths))

    def scene_sample_tokens(self, scene):
        return [f"{scene}-{k}" for k in range(self._lengths[scene])]

    def frames(self, scene):
        return [(scene, k) for k in range(self._lengths[scene])]


def _check_windows(windows, source, window_length):
    """Every scene's windows are consecutive, in time order, and cover the scene's frames once."""
    by_scene = {}
    for w in windows:
        by_scene.setdefault(w.scene_token, []).append(w)
    for scene, ws in by_scene.items():
        assert [w.window_index for w in ws] == list(range(len(ws)))
        assert [w.is_first for w in ws] == [True] + [False] * (len(ws) - 1)
        assert all(len(w.frames) <= window_length for w in ws)
        frames = [f for w in ws for f in w.frames]
        assert frames == source.frames(scene)[:len(frames)]
        # a scene's windows are not interleaved with another scene's
        positions = [k for k, w in enumerate(windows) if w.scene_token == scene]
        assert positions == list(range(positions[0], positions[0] + len(positions)))
    return by_scene


def test_windows_and_seeded_order():
    source = _StubSource([7, 3, 10, 1, 5])
    dataset = SceneWindowDataset(source, window_length=3, seed=4)
    epoch0 = list(dataset)
    by_scene = _check_windows(epoch0, source, 3)
    assert set(by_scene) == set(source.scene_tokens)
    assert [len(by_scene[s]) for s in source.scene_tokens] == [3, 1, 4, 1, 2]
    assert all(ws[-1].is_last and not any(w.is_last for w in ws[:-1]) for ws in by_scene.values())
    assert len(dataset) == len(epoch0) == 11
    # deterministic for a seed, a new order each epoch, another order for another seed
    order = lambda ws: [w.scene_token for w in ws if w.is_first]  # noqa: E731
    assert order(list(SceneWindowDataset(source, 3, seed=4))) == order(epoch0)
    dataset.set_epoch(1)
    orders = {tuple(order(epoch0)), tuple(order(list(dataset))), tuple(order(list(SceneWindowDataset(source, 3, 5))))}
    assert len(orders) == 3


def test_ddp_shards_whole_scenes_with_equal_steps():
    source = _StubSource([9, 2, 4, 12, 3, 6, 5])
    shards = [list(SceneWindowDataset(source, 2, seed=1, rank=r, world_size=3)) for r in range(3)]
    assert len({len(s) for s in shards}) == 1 and len(shards[0]) > 0
    scenes = [{w.scene_token for w in s} for s in shards]
    assert not (scenes[0] & scenes[1] or scenes[0] & scenes[2] or scenes[1] & scenes[2])
    for shard in shards:
        _check_windows(shard, source, 2)
    assert assign_scenes([5, 1, 1, 1, 4], 2) == [[0], [1, 2, 3, 4]]


def test_workers_keep_the_order():
    source = _StubSource([4, 6, 3])
    dataset = SceneWindowDataset(source, 2, seed=0)
    expected = [(w.scene_token, w.window_index) for w in dataset]
    loader = torch.utils.data.DataLoader(dataset, batch_size=None, num_workers=2)
    assert [(w.scene_token, w.window_index) for w in loader] == expected


def test_bad_window_length():
    with pytest.raises(ValueError, match="window_length"):
        SceneWindowDataset(_StubSource([3]), window_length=-2)


@pytest.fixture(scope="module")
def datamodule(synthetic_root):
    return SceneWindowDataModule(synthetic=SMALL.to_dict(), synthetic_root=synthetic_root, window_length=15,
                                 seed=3)


def test_synthetic_defaults_train_and_val(datamodule):
    datamodule.setup("fit")
    assert datamodule.split == "synth_val" and datamodule.train_split == "synth_train"
    assert datamodule.has_annotations
    windows = list(datamodule.train_dataloader())
    assert all(isinstance(w, SceneWindow) for w in windows)
    assert len(windows) == SMALL.num_train_scenes * 3  # 40 frames in windows of 15, 15, 10
    _check_windows(windows, datamodule.train_source, 15)
    labelled = [d for w in windows for f in w.frames for d in f.detections.values()]
    assert all(d.is_true is not None and d.gt_instance is not None for d in labelled)
    val = list(datamodule.val_dataloader())
    assert [w.scene_token for w in val] == datamodule.val_source.scene_tokens
    assert all(w.is_first and w.is_last and w.frames == datamodule.val_source.frames(w.scene_token) for w in val)


def test_hydra_data_node_as_keywords(synthetic_root):
    # the shape of conf/data/synthetic.yaml with an explicit root
    dm = SceneWindowDataModule(kind="synthetic", dataroot=synthetic_root, version=SMALL.version, split="synth_val",
                               detections=None, train_split="synth_train", train_detections=None, bev="synthetic",
                               roi_half_width=54.0, window_length=8, seed=0, synthetic=SMALL.to_dict(),
                               test_split="synth_test", test_detections=None)
    dm.setup("fit")
    assert dm.detections == synthetic_root / "detections" / "val.json"
    assert dm.train_detections == synthetic_root / "detections" / "train.json"
    assert dm.test_detections == synthetic_root / "detections" / "test.json"
    assert len(dm.test_source.scene_tokens) == SMALL.num_test_scenes and dm.test_source.has_annotations
    assert not set(dm.test_source.scene_tokens) & set(dm.val_source.scene_tokens + dm.train_source.scene_tokens)
    with pytest.raises(ValueError, match="data.kind must be 'synthetic' or 'nuscenes'"):
        SceneWindowDataModule(kind="kitti")
    with pytest.raises(ValueError, match="data.kind=nuscenes needs data.dataroot"):
        SceneWindowDataModule(kind="nuscenes")


def test_nuscenes_root_needs_version_and_split(synthetic_root):
    with pytest.raises(ValueError, match=r"data=nuscenes needs data.version, data.split"):
        SceneWindowDataModule(dataroot=synthetic_root).setup("fit")
    dm = SceneWindowDataModule(dataroot=synthetic_root, version=SMALL.version, split="synth_val",
                               detections=synthetic_root / "detections" / "val.json")
    assert dm.train_source is None and dm.test_source is None
    with pytest.raises(ValueError, match="data.test_split and data.test_detections go together"):
        SceneWindowDataModule(dataroot=synthetic_root, version=SMALL.version, split="synth_val",
                              detections=synthetic_root / "detections" / "val.json", test_split="synth_test").setup()
    with pytest.raises(ValueError, match="training needs data.train_split and data.train_detections"):
        dm.train_dataloader()


class _Recorder(lightning.LightningModule):
    def __init__(self):
        super().__init__()
        self.weight = torch.nn.Parameter(torch.zeros(1))
        self.seen = []

    def training_step(self, window, batch_idx):
        self.seen.append((self.current_epoch, window.scene_token, window.window_index, len(window.frames)))
        return (self.weight**2).sum() + 1.0

    def configure_optimizers(self):
        return torch.optim.SGD(self.parameters(), lr=0.1)


def test_lightning_fit_gets_one_window_per_step_and_a_new_order_each_epoch(datamodule):
    model = _Recorder()
    trainer = lightning.Trainer(max_epochs=2, accelerator="cpu", logger=False, enable_checkpointing=False,
                                enable_progress_bar=False, enable_model_summary=False, limit_val_batches=0)
    trainer.fit(model, datamodule=datamodule)
    per_epoch = [[s for e, s, w, _ in model.seen if e == epoch and w == 0] for epoch in (0, 1)]
    assert sorted(per_epoch[0]) == sorted(per_epoch[1]) == sorted(datamodule.train_source.scene_tokens)
    assert per_epoch[0] != per_epoch[1]
    # epoch e of the fit is the dataset's epoch e (so a resumed run continues the same sequence)
    dataset = SceneWindowDataset(datamodule.train_source, 15, seed=3)
    for epoch in (0, 1):
        dataset.set_epoch(epoch)
        assert per_epoch[epoch] == [scene for scene, w, *_ in dataset.items() if w == 0]
    assert [n for *_, n in model.seen[:3]] == [15, 15, 10]
