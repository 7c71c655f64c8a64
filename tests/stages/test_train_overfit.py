"""Bin & Delta models fit 20 samples to under 5 degrees, trained through the command line on the
`dictionary` stage's own output (its Euclidean k-means labels and soft labels, not a test
fixture's).

Chain: `posepipe synth renderforcnn` (20 renders of `car`) -> `prepare renderforcnn` (32 px) ->
`dictionary --k 4 --label "" --gamma 10` -> `train MODEL --sources rendered --per-category 10`
(every step sees all 20 samples) -> `load_predictor` on the same 20 images. The evaluate stage
scores the Pascal3D test split, not training samples, so the fit is measured with the API the
evaluate stage uses (posepipe.training.predict).

Convention: errors are geodesic angles (degrees) between the predicted and the stored camera
rotations (posepipe.geometry).
"""

from pathlib import Path

import h5py
import numpy as np
import pytest

from posepipe.geometry import so3 as geo
from posepipe.training.predict import load_predictor

from helpers.small_chain import cli, cli_args

pytestmark = [pytest.mark.usefixtures("one_torch_thread"), pytest.mark.slow]
# Steps a phase. mg+ trains one epoch of its ms+ warm-up first (the paper's), and the "epoch"
# schedule multiplies lr by lr_decay = 0.1 after it, so its own loss would run at lr / 10. On the
# textured built-in renders two of the 20 are one model 11.5 degrees apart (azimuth 307 / 313, tilt
# -3 / -12), and at lr / 10 one of them stayed at 7.3 degrees after 600 steps and 7.5 after 900
# (its bin right, p = 0.9998); without the decay all 20 are under 1.5 at 600 (without the warm-up,
# 1200 steps at lr: under 1.1). No bug: the fit of the main phase needs its full learning rate here.
STEPS = {"mg+": 600, "mp": 250, "mxp": 250}
LR_DECAY = {"mg+": 1.0}


@pytest.fixture(scope="module")
def dictionary_workdir(tmp_path_factory):
    workdir = tmp_path_factory.mktemp("overfit") / "work"
    for name, values in (("synth-renderforcnn", {"per_class": 20, "classes": ["car"], "seed": 0}),
                         ("prepare-renderforcnn", {"size": 32}),
                         ("dictionary", {"k": 4, "label": [], "gamma": 10.0})):
        result = cli(workdir, *cli_args(name, values))
        assert result.exit_code == 0, result.output
    return workdir


@pytest.mark.parametrize("model", ["mg+", "mp", "mxp"])
def test_model_fits_its_20_training_samples_under_5_degrees_through_the_cli(dictionary_workdir, model):
    """All 20 under 5 degrees (measured: mp and mxp under 3.5, mg+ under 1.5)."""
    values = {"model": model, "network.backbone": "small", "network.image_size": 32, "epochs": 1,
              "data.steps_per_epoch": STEPS[model], "data.workers": 0, "device": "cpu", "loss.k": 4,
              "data.dictionary": "dictionary.h5",
              "data.sources": "rendered", "data.per_category": 10, "optim.lr": 3e-3, "seed": 0,
              **({"optim.lr_decay": LR_DECAY[model]} if model in LR_DECAY else {})}
    result = cli(dictionary_workdir, *cli_args("train", values))
    assert result.exit_code == 0, result.output
    run = Path(result.output.strip().splitlines()[-1])
    predictor = load_predictor(run / "trial-0")
    with h5py.File(dictionary_workdir / "rendered.h5", "r") as fh:
        images, rotations = fh["images"][()], fh["rotation"][()]
    assert len(images) == 20
    out = predictor.predict(images, ["car"] * 20)
    errors = np.degrees(geo.rotmat_geodesic_distance(out["rotation"], rotations))
    # measured (seed 0, threads 1): mp and mxp all 20 under 3.5 at 250 steps (at 150 mp's worst was
    # 5.3); mg+ all 20 under 1.5 at 600 steps a phase without the lr decay (STEPS, LR_DECAY).
    assert (errors < 5.0).all(), np.round(np.sort(errors), 1)
