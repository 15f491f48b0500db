"""scripts/clutter_ratios.py and nn/clutter.py density_ratios: what a checkpoint's clutter network learned, read
at the right input columns, from the checkpoint file, and a clear error for a model without one."""

import importlib.util
import math
import sys
from pathlib import Path

import pytest
import torch

from nebp_lightning.data.classes import TRACKING_CLASSES
from nebp_lightning.nn.clutter import ESTABLISHED_EXISTENCE, ClutterNetwork, density_ratios
from nebp_lightning.nn.features import PROXIMITY_MAX_DISTANCE
from test_eval_cli import save_checkpoint, training_module

C = len(TRACKING_CLASSES)


def _load_script():
    spec = importlib.util.spec_from_file_location("clutter_ratios", Path(__file__).resolve().parents[1] / "scripts"
                                                  / "clutter_ratios.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    return module


clutter_ratios = _load_script()


def linear_network():
    """D_Clu without hidden layers: logit = w . inputs + b, with distinct weights per input column
    (d_est, d_any, r_any, d_cross, the other PO's class, the point's class)."""
    net = ClutterNetwork(hidden=(), cross=True).double()
    layer = net.net[-1]
    gen = torch.Generator().manual_seed(0)
    with torch.no_grad():
        layer.weight.copy_(torch.randn(layer.weight.shape, generator=gen, dtype=torch.float64))
        layer.bias.fill_(0.3)
    return net, layer.weight[0].detach(), 0.3


def test_density_ratios_read_the_network_at_its_columns():
    net, w, b = linear_network()
    cap = PROXIMITY_MAX_DISTANCE
    d_est, d_any, r_any, d_cross, other, own_class = w[0], w[1], w[2], w[3], w[4:4 + C], w[4 + C:]
    distances = [0.5, 2.0, 7.0]
    table = density_ratios(net, distances)
    assert set(table) == set(TRACKING_CLASSES)
    truck, car = TRACKING_CLASSES.index("truck"), TRACKING_CLASSES.index("car")
    expected_own = [math.exp((d_est + d_any) * d / cap + r_any * ESTABLISHED_EXISTENCE + d_cross
                             + own_class[truck] + b) for d in distances]
    assert table["truck"]["own"] == pytest.approx(expected_own, rel=1e-12)
    expected_on_car = [math.exp(d_est + d_any + d_cross * d / cap + other[car] + own_class[truck] + b)
                       for d in distances]
    assert table["truck"]["car"] == pytest.approx(expected_on_car, rel=1e-12)
    assert set(table["truck"]) == {"own"} | (set(TRACKING_CLASSES) - {"truck"})
    assert set(density_ratios(ClutterNetwork(hidden=(4,)), distances)["car"]) == {"own"}  # no cross-class input


def test_the_script_prints_and_plots_a_checkpoints_ratios_and_names_a_model_without_them(tmp_path, capsys):
    module = training_module(tmp_path, "model/networks/clutter=intensity", "model.networks.clutter.cross=true",
                             "model.networks.clutter.hidden=[]")
    net, _, _ = linear_network()
    module.networks.clutter.load_state_dict(net.state_dict())
    ckpt = save_checkpoint(module, tmp_path / "epoch_000.ckpt")
    png = tmp_path / "ratios.png"
    assert clutter_ratios.main(["--ckpt", str(ckpt), "--plot", str(png)]) == 0
    out = capsys.readouterr().out
    assert png.stat().st_size > 0 and f"plot: {png}" in out
    truck = out[out.index("truck: p_FA / f_FA"):].splitlines()
    row = next(line for line in truck if line.split()[0] == "car").split()[1:]
    expected = density_ratios(net, clutter_ratios.DISTANCES)["truck"]["car"]
    assert [float(v) for v in row] == pytest.approx(expected, abs=0.051)

    plain = save_checkpoint(training_module(tmp_path), tmp_path / "no_clutter.ckpt")
    assert clutter_ratios.main(["--ckpt", str(plain)]) == 2
    assert f"{plain}: the model has no clutter network" in capsys.readouterr().err
    assert clutter_ratios.main(["--ckpt", str(tmp_path / "missing.ckpt")]) == 2
    assert "does not exist" in capsys.readouterr().err
