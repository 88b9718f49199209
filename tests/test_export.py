"""Save, load, evaluate: exported actors (weights + JSON spec), the run folder's models,
``torchrl-sc eval`` and its video."""

import hashlib
import json
import re
import shutil

import pytest
import torch
from tensordict import TensorDict
from torch import nn

from torchrl_sc import Population, make_actor, make_cem_trainer, make_ddpg_trainer, make_erl_trainer
from torchrl_sc.cli import main
from torchrl_sc.evaluate import VideoUnavailable, evaluate_run, video_backend
from torchrl_sc.export import ModelFileError, load_actor, load_spec, save_actor, save_population_member
from torchrl_sc.trainers.export import export_models


def _randomised(actor: nn.Module) -> nn.Module:
    with torch.no_grad():
        for p in actor.parameters():  # LayerNorm starts at 1 / 0: make every weight distinct
            p.normal_()
    return actor


def _obs(n: int = 16, dim: int = 11) -> TensorDict:
    return TensorDict(observation=torch.randn(n, dim), batch_size=[n])


# ----------------------------------------------------------------------------- files
@pytest.mark.parametrize("layer_norm, hidden", [(True, (64, 64)), (False, (32,)), (True, (8, 16, 8))])
def test_round_trip_is_bit_identical(tmp_path, layer_norm, hidden):
    actor = _randomised(make_actor(11, 3, hidden=hidden, layer_norm=layer_norm))
    path = save_actor(tmp_path / "actor.pt", actor, env="Hopper-v5", metadata={"seed": 3})
    loaded = load_actor(path)
    assert type(loaded).__name__ == "TensorDictModule"
    assert loaded.in_keys == ["observation"] and loaded.out_keys == ["action"]
    for key, value in actor.state_dict().items():
        assert torch.equal(loaded.state_dict()[key], value), key
    td = _obs()
    assert torch.equal(loaded(td.clone())["action"], actor(td.clone())["action"])
    spec = load_spec(path)
    assert spec["architecture"]["hidden"] == list(hidden) and spec["architecture"]["layer_norm"] is layer_norm
    assert spec["env"]["id"] == "Hopper-v5" and spec["env"]["action_low"] == [-1.0] * 3
    assert spec["metadata"] == {"seed": 3} and spec["versions"]["torchrl_sc"]


def test_weights_load_with_weights_only(tmp_path):
    actor = _randomised(make_actor(11, 3))
    path = save_actor(tmp_path / "actor.pt", actor)
    weights = torch.load(path, weights_only=True)
    assert isinstance(weights, dict) and set(weights) == set(actor.module.state_dict())
    assert all(type(v) is torch.Tensor and v.device.type == "cpu" for v in weights.values())
    assert load_spec(path)["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()


def test_loading_needs_only_the_two_files(tmp_path):
    actor = _randomised(make_actor(11, 3))
    td = _obs()
    expected = actor(td.clone())["action"]
    (tmp_path / "a").mkdir()
    save_actor(tmp_path / "a" / "x.pt", actor)
    moved = tmp_path / "elsewhere"
    moved.mkdir()
    for name in ("x.pt", "x.json"):
        shutil.move(tmp_path / "a" / name, moved / name)
    shutil.rmtree(tmp_path / "a")
    del actor
    assert torch.equal(load_actor(moved / "x.json")(td.clone())["action"], expected)


def test_population_member_is_exported_without_its_population(tmp_path):
    pop = Population.from_factory(lambda: _randomised(make_actor(11, 3)), n=5)
    obs = torch.randn(7, 11)
    path = save_population_member(tmp_path / "m.pt", pop, 3, env="Hopper-v5", metadata={"fitness": 1.5})
    row = pop.params[3].flatten_keys(".").clone()
    expected = pop.individual(3)(TensorDict(observation=obs))["action"]
    close = pop(obs, [3])[0]  # the population's batched forward: the same up to rounding
    del pop
    weights = torch.load(path, weights_only=True)
    assert set(weights) == set(row.keys()) and all(torch.equal(weights[k], row[k]) for k in weights)
    # one row of the stacked params, not the whole [5] storage
    assert sum(v.untyped_storage().nbytes() for v in weights.values()) == sum(v.nbytes for v in row.values())
    loaded = load_actor(path)
    assert torch.equal(loaded.module(obs), expected)
    assert torch.allclose(loaded.module(obs), close, atol=1e-5)


def test_env_bounds_map_tanh_onto_the_env(tmp_path):
    actor = _randomised(make_actor(3, 1, hidden=(8,)))
    path = save_actor(tmp_path / "p.pt", actor, env="Pendulum-v1")
    td = _obs(5, 3)
    raw = load_actor(path)(td.clone())["action"]
    scaled = load_actor(path, env_bounds=True)(td.clone())["action"]
    assert torch.allclose(scaled, 2.0 * raw) and scaled.abs().max() > 1.0


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (
            dict(actor=nn.Sequential(nn.Linear(11, 64), nn.ReLU(), nn.Linear(64, 3))),
            "actor: must have the architecture",
        ),
        (dict(env="Ant-v5"), "env: Ant-v5 has obs_dim=105"),
        (dict(hidden=(32, 32)), "hidden: the actor has hidden=[64, 64]"),
        (dict(metadata={"x": object()}), "metadata: must be JSON-serialisable"),
        (dict(path="actor.pth"), "path: must name the weights file NAME.pt"),
        (dict(path="nowhere/actor.pt"), "path: folder 'nowhere' does not exist"),
    ],
)
def test_bad_save_arguments_fail_before_writing(tmp_path, kwargs, message):
    kwargs = {"path": tmp_path / "actor.pt", "actor": make_actor(11, 3), **kwargs}
    with pytest.raises(ValueError, match=re.escape(message)):
        save_actor(kwargs.pop("path"), kwargs.pop("actor"), **kwargs)
    assert list(tmp_path.iterdir()) == []


def test_bad_population_index_fails_before_writing(tmp_path):
    pop = Population.from_factory(lambda: make_actor(3, 1), n=2)
    with pytest.raises(ValueError, match=re.escape("index: must be an integer in [0, 1], got 2")):
        save_population_member(tmp_path / "m.pt", pop, 2)
    assert list(tmp_path.iterdir()) == []


def _corrupt(folder, how):
    pt, spec_path = folder / "champion.pt", folder / "champion.json"
    spec = json.loads(spec_path.read_text())
    if how == "truncated":
        pt.write_bytes(pt.read_bytes()[:100])
        return "checksum differs"
    if how == "no spec":
        spec_path.unlink()
        return "champion.json: no such file"
    if how == "no weights":
        pt.unlink()
        return "champion.pt: no such file"
    if how == "spec not json":
        spec_path.write_text("{not json")
        return "not a readable JSON spec"
    if how == "wrong architecture":
        spec["architecture"]["hidden"] = [32, 32]
    elif how == "pickled code":  # a valid checksum, but the file holds a module, not tensors
        torch.save(nn.Linear(2, 2), pt)
        spec["sha256"] = hashlib.sha256(pt.read_bytes()).hexdigest()
    elif how == "not an actor spec":
        spec["format"] = "something else"
    elif how == "other env":  # a Hopper actor's spec edited to Walker2d (17 observations, 6 actions)
        spec["env"]["id"] = "Walker2d-v5"
    elif how == "unknown env":
        spec["env"]["id"] = "Hoper-v5"
    spec_path.write_text(json.dumps(spec))
    return {
        "wrong architecture": "weights do not fit the spec's architecture",
        "pickled code": "not a readable weights file",
        "not an actor spec": "not a torchrl_sc actor spec",
        "other env": "env Walker2d-v5 has observation size 17",
        "unknown env": "unknown gymnasium id 'Hoper-v5'",
    }[how]


@pytest.mark.parametrize(
    "how",
    ["truncated", "no spec", "no weights", "spec not json", "wrong architecture", "pickled code", "not an actor spec"],
)
def test_bad_model_files_raise_one_line(tmp_path, how):
    save_actor(tmp_path / "champion.pt", make_actor(11, 3), env="Hopper-v5")
    message = _corrupt(tmp_path, how)
    with pytest.raises(ModelFileError, match=re.escape(message)) as err:
        load_actor(tmp_path)  # a folder: its champion
    assert "\n" not in str(err.value)


# ----------------------------------------------------------------------------- trainers
def test_export_models_writes_the_champion_and_the_rl_actor(tmp_path):
    trainer = make_erl_trainer(env="Hopper-v5", frames=300, pop_size=3, progress_bar=False, updates_per_frame=0.1)
    trainer.train()
    written = export_models(trainer, tmp_path)
    assert sorted(written) == ["champion", "rl"]
    champion = torch.load(written["champion"], weights_only=True)
    for key, value in trainer.ranking.record.champion.params[0].flatten_keys(".").items():
        assert torch.equal(champion[key], value), key
    rl = load_actor(written["rl"])
    for key, value in trainer.agent.actor.state_dict().items():
        assert torch.equal(rl.state_dict()[key], value), key
    meta = load_spec(written["champion"])["metadata"]
    assert meta["source"] == "champion" and meta["algo"] == "erl"
    assert meta["fitness"] == trainer.ranking.record.fitness and meta["generation"] == trainer.generation


def test_export_models_of_rl_alone_and_of_the_cem(tmp_path):
    ddpg = make_ddpg_trainer(env="Hopper-v5", frames=100, progress_bar=False, updates_per_frame=0.1)
    ddpg.train()
    (tmp_path / "ddpg").mkdir()
    written = export_models(ddpg, tmp_path / "ddpg")
    assert sorted(written) == ["champion", "rl"]  # RL alone: the RL actor is the champion
    assert written["champion"].read_bytes() == written["rl"].read_bytes()
    cem = make_cem_trainer(env="Hopper-v5", frames=100, pop_size=4, progress_bar=False)
    cem.train()
    (tmp_path / "cem").mkdir()
    written = export_models(cem, tmp_path / "cem")
    assert sorted(written) == ["champion", "mean"]
    mean = cem.evolution.algorithm.mean_population(cem.population)
    obs = torch.randn(4, 11)
    assert torch.equal(load_actor(written["mean"]).module(obs), mean.individual(0).module(obs))
    assert not torch.equal(mean.flat(), cem.population.flat()[:1])  # the mean, not a sample


def test_export_models_needs_a_folder():
    trainer = make_ddpg_trainer(env="Hopper-v5", frames=100, progress_bar=False)
    with pytest.raises(ValueError, match="run_dir: the trainer has no run_dir"):
        export_models(trainer)


# ----------------------------------------------------------------------------- torchrl-sc eval
@pytest.fixture(scope="module")
def trained_run(tmp_path_factory):
    """``torchrl-sc train`` on Hopper-v5 with a tiny budget; its run folder."""
    log_dir = tmp_path_factory.mktemp("runs")
    args = ["frames=1500", "pop_size=3", "trials=1", "test_episodes=1", "updates_per_frame=0.1", "batch_size=32"]
    assert main(["train", *args, "progress_bar=false", "logger=none", f"log_dir={log_dir}"]) == 0
    (run_dir,) = list(log_dir.iterdir())
    return run_dir


def test_train_writes_models_and_eval_reads_them(trained_run, tmp_path, capsys):
    for name in ("champion.pt", "champion.json", "rl_actor.pt", "rl_actor.json"):
        assert (trained_run / name).is_file(), name
    run = tmp_path / "run"
    shutil.copytree(trained_run, run)
    capsys.readouterr()
    assert main(["eval", str(run), "episodes=3", "seed=4"]) == 0
    out = capsys.readouterr().out.strip()
    assert re.fullmatch(r"champion on Hopper-v5: -?\d+\.\d \+- \d+\.\d over 3 episodes", out), out
    result = json.loads((run / "eval.json").read_text())["champion"]
    assert len(result["returns"]) == 3 and len(set(result["episode_seeds"])) == 3
    assert f"{result['mean']:.1f} +- {result['std']:.1f}" in out
    # the same seed gives the same episodes; the RL actor's result joins the champion's
    assert evaluate_run(run, episodes=3, seed=4)["returns"] == result["returns"]
    assert main(["eval", str(run), "episodes=2", "actor=rl"]) == 0
    assert sorted(json.loads((run / "eval.json").read_text())) == ["champion", "rl"]
    assert capsys.readouterr().out.startswith("rl_actor on Hopper-v5:")


@pytest.mark.parametrize(
    "setup, args, message",
    [
        (None, [], "is not a folder"),
        ("empty", [], "it has no exported model"),
        ("truncated", [], "checksum differs"),
        ("pickled code", [], "not a readable weights file"),
        ("other env", [], "env Walker2d-v5 has observation size 17 and action size 6, the weights in"),
        ("unknown env", [], "champion.json: env: unknown gymnasium id 'Hoper-v5'; did you mean 'Hopper-v5'?"),
        ("copy", ["episodes=0"], "episodes: must be an integer >= 1, got 0"),
        ("copy", ["actor=best"], "actor: must be one of champion, rl, mean"),
        ("copy", ["actor=mean"], "cem_mean.pt: no such file; it has actor=champion, rl"),
        ("copy", ["bogus=1"], "unknown option 'bogus'"),
        ("copy", ["video=maybe"], "video: must be true or false"),
    ],
)
def test_bad_run_dir_or_options_exit_2_with_one_line(trained_run, tmp_path, capsys, setup, args, message):
    run = tmp_path / "run"
    if setup == "empty":
        run.mkdir()
    elif setup is not None:
        shutil.copytree(trained_run, run)
        if setup != "copy":
            _corrupt(run, setup)
    assert main(["eval", str(run), *args]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and message in err and err.count("\n") == 1, err
    assert not (run / "eval.json").exists()


def _expect_video_or_reason(rc, err, run, steps):
    """A real mp4 of ``steps`` steps where this machine renders, else exit 2 and the reason."""
    if rc == 0:
        import imageio.v2 as iio

        result = json.loads((run / "eval.json").read_text())["champion"]
        video = result["video"]
        assert video["path"].endswith("champion__seed0.mp4") and video["steps"] <= steps
        reader = iio.get_reader(video["path"])
        frames = [reader.get_data(i) for i in range(video["frames"])]
        assert video["frames"] == video["steps"] + 1  # the reset frame, then one per step
        assert frames[0].shape == (480, 480, 3) and frames[-1].std() > 0  # a rendered scene, not a blank
        return "video"
    assert rc == 2 and err.startswith("error: video=true") and err.count("\n") == 1, err
    assert not (run / "eval.json").exists() and not list((run / "videos").glob("*.mp4"))
    return "reason"


def test_video_of_the_champion(trained_run, tmp_path, capsys, monkeypatch):
    monkeypatch.delenv("MUJOCO_GL", raising=False)
    monkeypatch.delenv("PYOPENGL_PLATFORM", raising=False)
    run = tmp_path / "run"
    shutil.copytree(trained_run, run)
    try:
        video_backend("Hopper-v5")
        renders = True
    except VideoUnavailable:
        renders = False
    rc = main(["eval", str(run), "episodes=1", "video=true", "video_steps=5"])
    assert _expect_video_or_reason(rc, capsys.readouterr().err, run, 5) == ("video" if renders else "reason")


def test_video_without_a_renderer_or_writer_says_what_is_missing(trained_run, tmp_path, capsys, monkeypatch):
    run = tmp_path / "run"
    shutil.copytree(trained_run, run)
    # a backend gymnasium does not know: the probe fails like a missing GL library does
    monkeypatch.setenv("MUJOCO_GL", "nosuchgl")
    assert main(["eval", str(run), "video=true"]) == 2
    err = capsys.readouterr().err
    assert "MuJoCo cannot render offscreen here (MUJOCO_GL=nosuchgl:" in err and "libosmesa6" in err, err
    # no mp4 writer: said before any episode runs or anything is written
    import importlib.util

    find_spec = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "imageio_ffmpeg" else find_spec(name, *a)
    )
    assert main(["eval", str(run), "video=true"]) == 2
    err = capsys.readouterr().err
    assert "imageio-ffmpeg is not installed (pip install 'torchrl_sc[video]')" in err and err.count("\n") == 1
    assert not (run / "eval.json").exists()
