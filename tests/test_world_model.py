import os
import subprocess
import sys

import h5py
import http.server
import threading
import numpy as np
import pytest
import torch

from conftest import ONE_THREAD, ROOT, collect_episodes, load_script, one_line_error, write_d4rl

wm = load_script("world_model")


def first_rows(path, n):
    """The first n transitions of a dataset file: enough for a fit's bookkeeping, fast to train on."""
    return {k: v[:n] for k, v in wm.load_dataset(path, "Hopper-v4").items()}


def fit_args(**overrides):
    return wm.Args(**{"max_epochs": 30, "seed": 0, **overrides})


@pytest.fixture(scope="module")
def fitted(hopper_file):
    """A short fit on a few thousand hopper transitions, shared by the model tests."""
    torch.manual_seed(0)
    data = wm.load_dataset(hopper_file, "Hopper-v4")
    model = wm.GaussianEnsemble(11, 3)
    result = wm.fit_world_model(model, data, fit_args(), "cpu")
    return model, result


# ---- data loading ----
def test_load_d4rl_layout(hopper_file, hopper_episodes):
    data = wm.load_dataset(hopper_file, "Hopper-v4")
    n = sum(len(e) for e in hopper_episodes)
    assert data["observations"].shape == (n, 11) and data["next_observations"].shape == (n, 11)
    assert data["actions"].shape == (n, 3)
    assert data["observations"].dtype == np.float32 and data["terminals"].dtype == bool
    np.testing.assert_allclose(data["next_observations"][0], hopper_episodes[0][0][2], rtol=1e-6)
    # every episode ends in exactly one terminal or timeout
    assert (data["terminals"] | data["timeouts"]).sum() == len(hopper_episodes)


def test_bad_files_give_one_line_errors(tmp_path, hopper_file):
    with pytest.raises(SystemExit) as e:
        wm.load_dataset(str(tmp_path / "missing.hdf5"), "Hopper-v4")
    one_line_error(e, "missing.hdf5", "no such file")

    (tmp_path / "text.hdf5").write_text("not hdf5")
    with pytest.raises(SystemExit) as e:
        wm.load_dataset(str(tmp_path / "text.hdf5"), "Hopper-v4")
    one_line_error(e, "text.hdf5", "not an hdf5")

    with h5py.File(tmp_path / "keys.hdf5", "w") as f:
        f["observations"] = np.zeros((5, 11), np.float32)
        f["actions"] = np.zeros((5, 3), np.float32)
    with pytest.raises(SystemExit) as e:
        wm.load_dataset(str(tmp_path / "keys.hdf5"), "Hopper-v4")
    one_line_error(e, "keys.hdf5", "terminals", "timeouts")

    with pytest.raises(SystemExit) as e:
        wm.load_dataset(hopper_file, "HalfCheetah-v4")
    one_line_error(e, hopper_file, "17")


def _d4rl_table(path, n=5, obs=None, actions=None, terminals=None):
    with h5py.File(path, "w") as f:
        f["observations"] = np.zeros((n, 11), np.float32) if obs is None else obs
        f["next_observations"] = np.zeros((n, 11), np.float32)
        f["actions"] = np.zeros((n, 3), np.float32) if actions is None else actions
        f["terminals"] = np.zeros(n, bool) if terminals is None else terminals
        f["timeouts"] = np.zeros(n, bool)
    return str(path)


def test_malformed_tables_give_one_line_errors(tmp_path):
    nan_obs = np.zeros((5, 11), np.float32)
    nan_obs[2, 4] = np.nan
    cases = [(dict(actions=np.zeros((5, 6), np.float32)), "actions have shape (5, 6)", "(5, 3)"),
             (dict(terminals=np.zeros(4, bool)), "terminals/timeouts do not have 5 rows"),
             (dict(obs=nan_obs), "NaN or inf")]
    for i, (columns, *needles) in enumerate(cases):
        with pytest.raises(SystemExit) as e:
            wm.load_dataset(_d4rl_table(tmp_path / f"bad{i}.hdf5", **columns), "Hopper-v4")
        one_line_error(e, f"bad{i}.hdf5", *needles)
    with h5py.File(tmp_path / "minari.hdf5", "w") as f:  # another layout: a pointer to the converter
        f["episode_0/observations"] = np.zeros((3, 11), np.float32)
    with pytest.raises(SystemExit) as e:
        wm.load_dataset(str(tmp_path / "minari.hdf5"), "Hopper-v4")
    one_line_error(e, "minari.hdf5", "no observations, actions, next_observations", "scripts/to_d4rl.py")


def test_download_to_temporary_name_then_rename(tmp_path, hopper_file, monkeypatch):
    source = tmp_path / "mirror"
    source.mkdir()
    name = "hopper_medium_replay-v2.hdf5"
    os.symlink(hopper_file, source / name)
    monkeypatch.setattr(wm, "D4RL_URL", f"file://{source}/{{file_name}}")
    renames, real_replace = [], os.replace
    monkeypatch.setattr(os, "replace", lambda src, dst: renames.append((str(src), str(dst))) or real_replace(src, dst))
    path = wm.find_dataset("hopper", "medium-replay", str(tmp_path / "cache"), None)
    assert path == str(tmp_path / "cache" / "hopper_medium_replay-v2.hdf5")
    assert renames == [(path + ".part", path)]  # written under the temporary name, then renamed
    assert os.listdir(tmp_path / "cache") == ["hopper_medium_replay-v2.hdf5"]
    assert wm.load_dataset(path, "Hopper-v4")["observations"].shape[1] == 11


def test_failed_download_names_url_and_place(tmp_path, monkeypatch):
    monkeypatch.setattr(wm, "D4RL_URL", "http://127.0.0.1:9/{file_name}")
    with pytest.raises(SystemExit) as e:
        wm.find_dataset("hopper", "expert", str(tmp_path), None)
    one_line_error(e, "http://127.0.0.1:9/hopper_expert-v2.hdf5", str(tmp_path / "hopper_expert-v2.hdf5"))
    assert os.listdir(tmp_path) == []  # no partial file left


@pytest.fixture
def truncating_server():
    """An HTTP server that announces 1000 bytes, sends 10 and closes the connection."""
    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self):
            self.send_response(200)
            self.send_header("Content-Length", "1000")
            self.end_headers()
            self.wfile.write(b"0123456789")

        def log_message(self, *args):
            pass

    server = http.server.HTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield f"http://127.0.0.1:{server.server_address[1]}"
    server.shutdown()


@pytest.mark.parametrize("script", ["world_model", "rankirl_ml", "rankirl_rank", "rankirl_ml_rank"])
def test_truncated_download_is_an_error_and_leaves_no_file(tmp_path, truncating_server, script):
    path = tmp_path / "hopper_expert-v2.hdf5"
    with pytest.raises(SystemExit) as e:
        load_script(script).download(f"{truncating_server}/hopper_expert-v2.hdf5", str(path))
    one_line_error(e, "got 10 of 1000 bytes", str(path))
    assert os.listdir(tmp_path) == []  # neither the file nor its .part


# ---- the model ----
def test_shapes_and_log_variance_bounds():
    model = wm.GaussianEnsemble(11, 3, num_members=7, num_elites=5, input_clip=float("inf"))
    with torch.no_grad():
        model.max_logvar.fill_(0.3)
        model.min_logvar.fill_(-4.0)
    obs, act = 1000 * torch.randn(64, 11), 1000 * torch.randn(64, 3)  # far out: raw log-variances are extreme
    mean, logvar = model(obs, act)
    assert mean.shape == logvar.shape == (7, 64, 11)
    # the two soft clamps keep it in [min, min + softplus(max - min)], a hair above max
    upper = -4.0 + torch.nn.functional.softplus(torch.tensor(4.3))
    assert (logvar <= upper).all() and (logvar >= -4.0).all() and upper < 0.32
    assert logvar.max() > 0.29 and logvar.min() < -3.99  # both bounds are reached out there
    assert model(obs.expand(7, 64, 11), act.expand(7, 64, 3))[0].shape == (7, 64, 11)


def test_standardized_inputs_are_clipped():
    model = wm.GaussianEnsemble(11, 3, num_members=2, hidden_dim=16, input_clip=10.0)
    with torch.no_grad():
        model.input_mean.copy_(torch.linspace(-1, 1, 14))
        model.input_std.copy_(torch.linspace(0.5, 2, 14))
    x = torch.randn(8, 14)
    far = model.input_mean + 1000 * model.input_std * x.sign()  # 1000 stds out on each side
    edge = model.input_mean + 10 * model.input_std * x.sign()
    assert torch.allclose(model(far[:, :11], far[:, 11:])[0], model(edge[:, :11], edge[:, 11:])[0], atol=1e-5)
    inside = model.input_mean + 3 * model.input_std * x.sign()
    assert not torch.allclose(model(inside[:, :11], inside[:, 11:])[0], model(edge[:, :11], edge[:, 11:])[0])


def test_weights_are_vectorized():
    model = wm.GaussianEnsemble(11, 3, num_members=7)
    assert [tuple(l.weight.shape) for l in model.layers] == [(7, 14, 200), (7, 200, 200), (7, 200, 200), (7, 200, 200),
                                                             (7, 200, 22)]
    assert not any(isinstance(m, torch.nn.Linear) for m in model.modules())


@pytest.mark.parametrize("num_layers", [2, 4, 5])
def test_every_parameter_is_trained_with_its_layer_decay(monkeypatch, hopper_file, num_layers):
    groups = []
    real_adam = torch.optim.Adam
    monkeypatch.setattr(wm.torch.optim, "Adam", lambda params, **kw: groups.extend(params) or real_adam(params, **kw))
    model = wm.GaussianEnsemble(11, 3, num_layers=num_layers)
    wm.fit_world_model(model, wm.load_dataset(hopper_file, "Hopper-v4"), fit_args(max_epochs=1), "cpu")
    optimized = [id(p) for g in groups for p in g["params"]]
    assert sorted(optimized) == sorted(id(p) for p in model.parameters())  # each once, none left out
    decays = [g["weight_decay"] for g in groups if g["weight_decay"] > 0]
    assert decays == wm.GaussianEnsemble.weight_decays(num_layers) and len(decays) == num_layers + 1
    assert wm.GaussianEnsemble.weight_decays(4) == [2.5e-5, 5e-5, 7.5e-5, 7.5e-5, 1e-4]  # MBPO's, Offline ML-IRL's


def test_fit_lowers_nll_and_beats_no_change_baseline(fitted):
    model, result = fitted
    assert result["train_nll"][-1] < result["train_nll"][0] - 1.0
    test = collect_episodes("Hopper-v4", 1500, seed=123)
    obs, act, next_obs = (torch.as_tensor(np.array(x),
                                          dtype=torch.float32) for x in list(zip(*[s for e in test for s in e]))[:3])
    mse = wm.holdout_mse(model, obs, act, next_obs - obs)
    baseline = ((next_obs - obs) ** 2).mean()  # "nothing changes": s' = s, same per-dim mean as holdout_mse
    elites = model.elites
    assert mse[elites].mean() < 0.2 * baseline, (mse[elites].mean(), baseline)
    assert len(set(elites.tolist())) == 5
    # elites are the members with the lowest holdout MSE
    assert set(elites.tolist()) == set(np.argsort(result["holdout_mse"])[:5].tolist())
    # and they beat the constant predictor, whose MSE is the targets' variance, by far
    assert 0 < min(result["holdout_mse"]) < 0.5 * result["holdout_target_variance"]


def test_each_member_keeps_its_best_holdout_weights(fitted, hopper_file):
    model, result = fitted
    data = wm.load_dataset(hopper_file, "Hopper-v4")
    obs, act = torch.as_tensor(data["observations"]), torch.as_tensor(data["actions"])
    torch.manual_seed(0)  # replay the fixture's draws: the model's init, then the holdout split
    wm.GaussianEnsemble(11, 3)
    holdout = torch.randperm(len(obs))[: result["holdout_size"]]
    mse = wm.holdout_mse(model, obs[holdout], act[holdout],
                         torch.as_tensor(data["next_observations"])[holdout] - obs[holdout])
    # the weights are those of each member's best epoch
    torch.testing.assert_close(mse, torch.tensor(result["holdout_mse"]))
    assert result["epochs"] > 1


def test_training_stops_after_patience_epochs_without_a_gain(hopper_file):
    data = first_rows(hopper_file, 600)
    result = wm.fit_world_model(wm.GaussianEnsemble(11, 3, hidden_dim=16), data,
                                fit_args(max_epochs=50, patience=2, learning_rate=0.0), "cpu")
    assert result["epochs"] == 2  # no step moves the weights: no member ever gains 1%, so it stops at the patience


def test_save_load_predict_round_trip(tmp_path, fitted):
    model, result = fitted
    path = str(tmp_path / "wm" / "hopper.pt")
    wm.save_world_model(path, model, config=dict(obs_dim=11, act_dim=3, num_members=7, num_elites=5, hidden_dim=200,
                                                 num_layers=4),
                        env="hopper", elites=model.elites.tolist(), holdout_mse=result["holdout_mse"])
    assert os.listdir(tmp_path / "wm") == ["hopper.pt"]
    loaded = wm.load_world_model(path, "hopper", 11, 3, "cpu")
    obs, act = torch.randn(32, 11), torch.randn(32, 3)
    for a, b in zip(model(obs, act), loaded(obs, act)):
        torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert torch.equal(loaded.elites, model.elites) and torch.equal(loaded.input_std, model.input_std)
    with pytest.raises(SystemExit) as e:
        wm.load_world_model(path, "walker2d", 17, 6, "cpu")
    one_line_error(e, path, "hopper")


def test_rewards_are_never_read(tmp_path, hopper_episodes, monkeypatch):
    """Loading never opens the rewards, and the same fit on a file with true rewards and on one with NaN rewards gives
    identical weights."""
    read, get = [], h5py.Group.__getitem__
    monkeypatch.setattr(h5py.Group, "__getitem__", lambda group, key: read.append(key) or get(group, key))
    path = str(write_d4rl(tmp_path / "true.hdf5", hopper_episodes[:60], nan_rewards=False))
    for script in ("world_model", "rankirl_ml", "rankirl_rank", "rankirl_ml_rank"):  # each has its own copy
        monkeypatch.setitem(sys.modules, script, None)  # load_script's fresh import is put back by undo()
        read.clear()
        load_script(script).load_dataset(path, "Hopper-v4")
        assert "observations" in read and "rewards" not in read, (script, read)
    monkeypatch.undo()
    weights = []
    for nan in (True, False):
        path = write_d4rl(tmp_path / f"nan_{nan}.hdf5", hopper_episodes[:60], nan_rewards=nan)
        torch.manual_seed(0)
        model = wm.GaussianEnsemble(11, 3, num_members=3, num_elites=2, hidden_dim=32)
        wm.fit_world_model(model, wm.load_dataset(str(path), "Hopper-v4"), fit_args(max_epochs=2), "cpu")
        weights.append(model.state_dict())
    for k in weights[0]:
        assert torch.equal(weights[0][k], weights[1][k]), k


def test_cli_end_to_end(tmp_path, hopper_file):
    save = tmp_path / "model.pt"
    out = subprocess.run([sys.executable, "world_model.py", "--env", "hopper", "--dataset-path", hopper_file,
                          "--save-path", str(save),
                          "--max-epochs", "2", "--no-cuda", "--output-dir", str(tmp_path / "runs")],
                         cwd=ROOT, capture_output=True, text=True, timeout=300, env=ONE_THREAD)
    assert out.returncode == 0, out.stderr
    lines = out.stdout.strip().splitlines()
    epochs = [line for line in lines if line.startswith("epoch ")]
    # at --max-epochs 2: after epoch 1, one more (early stopping's 5 would be later); after epoch 2, none
    assert len(epochs) == 2 and "stops in 1-1 epochs, at most" in epochs[0]
    assert epochs[1].endswith("stops in 0-0 epochs, at most 0.0 min left")
    assert lines[-1].endswith(f"saved {save}") and "holdout mse" in lines[-1]
    assert "of the targets' variance" in lines[-1]
    checkpoint = torch.load(save, weights_only=True)
    assert {"state_dict", "config", "env", "dataset_path", "elites", "holdout_mse", "holdout_target_variance",
            "args"} <= set(checkpoint)
    assert len(checkpoint["holdout_mse"]) == 7 and len(checkpoint["elites"]) == 5
    events = [f for root, _, files in os.walk(tmp_path / "runs") for f in files if f.startswith("events.out.tfevents")]
    assert events


def test_cli_bad_input_is_one_clean_line(tmp_path, hopper_file):
    for flags, needle in [(["--dataset-path", str(tmp_path / "nope.hdf5")], "nope.hdf5: no such file"),
                          (["--dataset-path", hopper_file, "--num-elites", "8"],
                           "--num-elites 8 is more than --num-members 7"),
                          # a bad flag is caught before any data is looked for
                          (["--dataset-path", str(tmp_path / "nope.hdf5"), "--num-elites", "8"],
                           "--num-elites 8 is more than")]:
        out = subprocess.run([sys.executable, "world_model.py", "--env", "hopper", *flags, "--no-cuda", "--output-dir",
                              str(tmp_path)],
                             cwd=ROOT, capture_output=True, text=True, timeout=120, env=ONE_THREAD)
        assert out.returncode != 0 and "Traceback" not in out.stderr
        assert needle in out.stderr.strip().splitlines()[-1]
    assert not any(name.endswith(".pt") for _, _, names in os.walk(tmp_path) for name in names)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cli_on_cuda_trains_and_its_model_loads_on_cpu(tmp_path, hopper_file):
    """world_model.py on the GPU: one epoch ends near the CPU's holdout MSE, and the file it writes runs on a CPU."""
    mse = {}
    for flag in ("--cuda", "--no-cuda"):
        save = tmp_path / f"model{flag}.pt"
        out = subprocess.run([sys.executable, "world_model.py", "--env", "hopper", "--dataset-path", hopper_file,
                              "--save-path", str(save),
                              "--max-epochs", "1", flag, "--output-dir", str(tmp_path / "runs")],
                             cwd=ROOT, capture_output=True, text=True, timeout=300, env=ONE_THREAD)
        assert out.returncode == 0, out.stderr
        mse[flag] = np.array(torch.load(save, weights_only=True)["holdout_mse"])
    assert np.isfinite(mse["--cuda"]).all() and mse["--cuda"].mean() < 1.5 * mse["--no-cuda"].mean()
    model = load_script("world_model").load_world_model(str(tmp_path / "model--cuda.pt"), "hopper", 11, 3,
                                                        torch.device("cpu"))
    mean, logvar = model(torch.zeros(4, 11), torch.zeros(4, 3))
    assert mean.device.type == "cpu" and mean.shape == (7, 4, 11) and torch.isfinite(logvar).all()


# ---- the fit's parts, written out (each kills a mutant the end-to-end fit test let through) ----
def test_gaussian_nll_written_out_with_the_log_variance_bounds_term():
    torch.manual_seed(0)
    model = wm.GaussianEnsemble(11, 3, num_members=3, hidden_dim=16)
    with torch.no_grad():
        model.max_logvar.fill_(0.7)
        model.min_logvar.fill_(-3.0)
    obs, act, delta = torch.randn(3, 20, 11), torch.randn(3, 20, 3), torch.randn(3, 20, 11)
    mean, logvar = model(obs, act)
    expected = (((mean - delta) ** 2) * torch.exp(-logvar) + logvar).mean((1, 2)).sum() + 0.01 * (0.7 - -3.0) * 11
    torch.testing.assert_close(wm.gaussian_nll(model, obs, act, delta), expected)


def test_inputs_are_standardized_as_x_minus_mean_over_std():
    torch.manual_seed(0)
    model = wm.GaussianEnsemble(11, 3, num_members=2, hidden_dim=16)
    x = torch.randn(5, 14)
    plain = model(x[:, :11], x[:, 11:])
    mu, sd = torch.randn(14), torch.rand(14) + 0.5
    model.input_mean.copy_(mu)
    model.input_std.copy_(sd)
    y = x * sd + mu  # standardizes back to x
    for a, b in zip(plain, model(y[:, :11], y[:, 11:])):
        torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5)


def test_holdout_mse_is_the_same_in_chunks():
    torch.manual_seed(0)
    model = wm.GaussianEnsemble(11, 3, num_members=2, hidden_dim=16)
    obs, act, delta = torch.randn(50, 11), torch.randn(50, 3), torch.randn(50, 11)
    torch.testing.assert_close(wm.holdout_mse(model, obs, act, delta, chunk=7), wm.holdout_mse(model, obs, act, delta))


def test_a_gain_counts_only_above_one_percent_and_in_any_member(monkeypatch, hopper_file):
    data = first_rows(hopper_file, 600)
    # 0.5% everywhere: stop at patience; one member 3%: go on
    for gains, epochs in [([0.995] * 3, 2), ([0.97, 1.0, 1.0], 6)]:
        calls = []

        def holdout_mse(model, obs, act, delta, chunk=16384):
            calls.append(None)
            return torch.tensor(gains) ** (len(calls) - 1)  # the first call measures the untrained model

        monkeypatch.setattr(wm, "holdout_mse", holdout_mse)
        result = wm.fit_world_model(wm.GaussianEnsemble(11, 3, num_members=3, num_elites=2, hidden_dim=16), data,
                                    fit_args(max_epochs=6, patience=2), "cpu")
        assert result["epochs"] == epochs, gains


def test_standardization_and_the_reported_scale_come_from_their_splits(hopper_file):
    data = wm.load_dataset(hopper_file, "Hopper-v4")
    torch.manual_seed(0)
    model = wm.GaussianEnsemble(11, 3, num_members=2, num_elites=2, hidden_dim=16)
    result = wm.fit_world_model(model, data, fit_args(max_epochs=1), "cpu")
    torch.manual_seed(0)  # replay the draws: the model's init, then the split
    wm.GaussianEnsemble(11, 3, num_members=2, num_elites=2, hidden_dim=16)
    permutation = torch.randperm(len(data["observations"]))
    holdout, train = permutation[: result["holdout_size"]], permutation[result["holdout_size"]:]
    inputs = torch.cat([torch.as_tensor(data["observations"]), torch.as_tensor(data["actions"])], -1)[train]
    torch.testing.assert_close(model.input_mean, inputs.mean(0))
    # the scale the MSEs are reported against: the holdout targets' variance, averaged over state dims
    delta = torch.as_tensor(data["next_observations"]) - torch.as_tensor(data["observations"])
    assert result["holdout_target_variance"] == pytest.approx(delta[holdout].var(0, unbiased=False).mean().item(),
                                                              rel=1e-5)


def test_members_train_on_their_own_bootstrap_resamples(monkeypatch, hopper_file):
    data = first_rows(hopper_file, 1000)
    seen, nll = [], wm.gaussian_nll
    monkeypatch.setattr(wm, "gaussian_nll", lambda model, obs, act,
                        delta: seen.append(obs.detach()) or nll(model, obs, act, delta))
    wm.fit_world_model(wm.GaussianEnsemble(11, 3, num_members=3, num_elites=2, hidden_dim=16), data,
                       fit_args(max_epochs=1, batch_size=100), "cpu")
    rows = torch.cat(seen, 1)  # [E, rows of the epoch, 11]
    unique = [len(torch.unique(member_rows, dim=0)) for member_rows in rows]
    assert all(u < 0.8 * rows.shape[1] for u in unique) and len(set(unique)) > 1  # about 1 - 1/e distinct, per member


def test_train_nll_is_per_member(hopper_file):
    data = first_rows(hopper_file, 600)
    torch.manual_seed(0)
    model = wm.GaussianEnsemble(11, 3, num_members=4, num_elites=2, hidden_dim=16)
    result = wm.fit_world_model(model, data, fit_args(max_epochs=1, learning_rate=0.0), "cpu")
    obs, act = torch.as_tensor(data["observations"]), torch.as_tensor(data["actions"])
    # summed over members
    summed = wm.gaussian_nll(model, obs, act, torch.as_tensor(data["next_observations"]) - obs).item()
    assert result["train_nll"][0] == pytest.approx(summed / 4, rel=0.15)


def test_find_dataset_uses_a_file_already_in_the_data_dir(tmp_path, hopper_file, monkeypatch):
    name = "hopper_medium_replay-v2.hdf5"
    os.symlink(hopper_file, tmp_path / name)

    def no_download(url, path):
        raise AssertionError(f"downloaded {url}")

    monkeypatch.setattr(wm, "download", no_download)
    assert wm.find_dataset("hopper", "medium-replay", str(tmp_path), None) == str(tmp_path / name)
    # --dataset-path: taken as it is
    assert wm.find_dataset("hopper", "expert", str(tmp_path), "given.hdf5") == "given.hdf5"


def test_min_epochs_hold_off_the_stop_and_lower_the_learning_rate_once(monkeypatch, hopper_file, capsys):
    data = first_rows(hopper_file, 600)
    monkeypatch.setattr(wm, "holdout_mse", lambda model, obs, act, delta, chunk=16384: torch.ones(3))  # never a gain
    made = []

    class RecordedAdam(torch.optim.Adam):
        def __init__(self, *args, **kwargs):
            super().__init__(*args, **kwargs)
            made.append(self)

    monkeypatch.setattr(wm.torch.optim, "Adam", RecordedAdam)
    result = wm.fit_world_model(wm.GaussianEnsemble(11, 3, num_members=3, num_elites=2, hidden_dim=16), data,
                                fit_args(max_epochs=50, patience=2, min_epochs=7, learning_rate=1e-3), "cpu")
    # plateau at 2: lr x0.3 and the count starts again; plateau at 4 is still too early; 7 is the first allowed stop
    assert result["epochs"] == 7
    assert [group["lr"] for group in made[0].param_groups] == pytest.approx([3e-4] * len(made[0].param_groups))
    assert capsys.readouterr().out.count("learning rate x0.3") == 1


@pytest.mark.parametrize("flags, expected", [
    (dict(env="hopper", dataset="medium-replay"), (7, 0)),
    (dict(env="hopper", dataset="medium-expert"), (12, 0)),
    (dict(env="halfcheetah", dataset="medium-replay"), (11, 0)),
    (dict(env="walker2d", dataset="medium-replay"), (13, 350)),
    (dict(env="walker2d", dataset="random"), (7, 0)),  # a pair the reference does not list
    (dict(env="walker2d", dataset="medium", num_members=9, min_epochs=20), (9, 20)),  # flags win
    (dict(env="walker2d", dataset="medium", max_epochs=100), (8, 100)),  # a cap by hand wins over the minimum
])
def test_per_task_world_model_defaults(flags, expected):
    args = wm.resolve(wm.Args(**flags))
    assert (args.num_members, args.min_epochs) == expected


# ---- a stopped training resumes ----
class StopAt:
    """A tensorboard writer stand-in that, in epoch `epoch`, requests a stop (as a signal would) or crashes."""

    def __init__(self, epoch, stop, crash=False):
        self.epoch, self.stop, self.crash = epoch, stop, crash

    def add_scalar(self, name, value, epoch):
        if epoch == self.epoch and self.crash:
            raise KeyboardInterrupt  # the process dies here, after the epoch's training, before any save
        if epoch == self.epoch:
            self.stop.append("SIGTERM")


def small_fit(data, state_path, args, stop=(), writer=None):
    torch.manual_seed(0)
    model = wm.GaussianEnsemble(11, 3, num_members=3, num_elites=2, hidden_dim=32)
    return model, wm.fit_world_model(model, data, args, "cpu", writer, state_path, stop)


@pytest.mark.parametrize("crash", [False, True])
def test_a_stopped_or_crashed_fit_resumes_to_the_same_weights(tmp_path, hopper_file, crash):
    data, state_path = first_rows(hopper_file, 1500), str(tmp_path / "hopper.training.pt")
    args = fit_args(max_epochs=7, patience=50, checkpoint_every=2)
    whole, whole_result = small_fit(data, None, args)

    stop = []
    if crash:  # dies in epoch 5: the state saved after epoch 4 is the last
        with pytest.raises(KeyboardInterrupt):
            small_fit(data, state_path, args, stop, StopAt(5, stop, crash=True))
    else:  # a signal in epoch 3: the state is saved after it
        assert small_fit(data, state_path, args, stop, StopAt(3, stop))[1] is None
    state = torch.load(state_path, weights_only=True)
    assert state["epoch"] == (4 if crash else 3)
    state["elapsed"] += 600  # as if the epochs before the stop had taken 10 min
    torch.save(state, state_path)

    resumed, result = small_fit(data, state_path, args)
    assert result["epochs"] == whole_result["epochs"] == 7
    assert result["minutes"] >= 10 > whole_result["minutes"]  # the training time counts the part before the stop
    assert result["train_nll"] == whole_result["train_nll"] and result["holdout_mse"] == whole_result["holdout_mse"]
    for k, v in whole.state_dict().items():
        assert torch.equal(resumed.state_dict()[k], v), k

    with pytest.raises(SystemExit) as e:  # another setting would not continue the same training
        small_fit(data, state_path, fit_args(max_epochs=7, patience=50, learning_rate=2e-3))
    one_line_error(e, state_path, "--learning-rate 0.001 -> 0.002", "delete the file")


def test_cli_stops_on_sigterm_and_the_same_command_resumes(tmp_path, hopper_file):
    def command(save):
        return [sys.executable, "world_model.py", "--env", "hopper", "--dataset-path", hopper_file, "--save-path",
                str(save), "--max-epochs", "6", "--patience", "50", "--no-cuda", "--output-dir", str(tmp_path / "runs")]

    whole = subprocess.run(command(tmp_path / "whole.pt"), cwd=ROOT, capture_output=True, text=True, timeout=300,
                           env=ONE_THREAD)
    assert whole.returncode == 0, whole.stderr
    save = tmp_path / "wm" / "hopper.pt"
    run = subprocess.Popen(command(save), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                           env=ONE_THREAD)
    for line in run.stdout:
        if line.startswith("epoch 1:"):
            run.send_signal(subprocess.signal.SIGTERM)
            break
    out = run.stdout.read()
    assert run.wait(timeout=300) == 0, out
    assert "SIGTERM: stopping after this epoch" in out and "the same command resumes it" in out
    assert sorted(os.listdir(tmp_path / "wm")) == ["hopper.training.pt"]  # no model file as if finished

    resumed = subprocess.run(command(save), cwd=ROOT, capture_output=True, text=True, timeout=300, env=ONE_THREAD)
    assert resumed.returncode == 0, resumed.stderr
    assert "hopper.training.pt: resuming from epoch" in resumed.stdout
    assert sorted(os.listdir(tmp_path / "wm")) == ["hopper.pt"]  # the state is gone once the model is saved
    a, b = (torch.load(p, weights_only=True)["state_dict"] for p in (tmp_path / "whole.pt", save))
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_checkpoint_every_must_be_positive():
    with pytest.raises(SystemExit) as e:
        wm.resolve(wm.Args(checkpoint_every=0))
    one_line_error(e, "--checkpoint-every 0")
