"""Ilov3SplatModel on the CPU: the RGB path, the fused semantic render, and densification of the semantic fields."""

from __future__ import annotations

import math

import pytest
import torch
from joint_models import camera, small_language_field
from nerfstudio.data.scene_box import SceneBox

from ilov3splat_ns.encoders.base import TextEncoderSpec
from ilov3splat_ns.formats.cache_record import SEMANTICS_METADATA_KEY, SemanticsRecord
from ilov3splat_ns.ilov3splat_model import Ilov3SplatModel, Ilov3SplatModelConfig, SemanticConfigError


def make_model(num_points: int = 200, seed: int = 0, **overrides) -> Ilov3SplatModel:
    generator = torch.Generator().manual_seed(seed)
    points = (torch.rand(num_points, 3, generator=generator) - 0.5) * 0.6
    colors = torch.randint(0, 256, (num_points, 3), generator=generator).float()
    config = Ilov3SplatModelConfig(
        language_field=small_language_field(),
        clip_dim=12,
        dino_dim=5,
        dino_code_dim=3,
        decoder_hidden_dim=16,
        decoder_hidden_layers=1,
        semantic_start_step=0,
        sh_degree=1,
        background_color="black",  # training draws a random background per render otherwise
        **overrides,
    )
    model = config.setup(scene_box=SceneBox(aabb=torch.tensor([[-1.0, -1, -1], [1, 1, 1]])), num_train_data=4,
                         seed_points=(points, colors))  # fmt: skip
    model.semantic_supervision = True
    return model


def test_seed_colours_initialise_sh_on_cpu() -> None:
    model = make_model()
    # splatfacto's own initialisation calls .cuda(); ours must give the same SH DC values on the CPU.
    points_rgb = model.seed_points[1] / 255
    expected = (points_rgb - 0.5) / 0.28209479177387814
    assert torch.allclose(model.gauss_params["features_dc"], expected, atol=1e-6)
    assert torch.count_nonzero(model.gauss_params["features_rest"]) == 0


def test_feature_channels_do_not_change_rgb() -> None:
    model = make_model()
    model.train()
    model.step = 1500  # SH degree 1 active
    model.optimizers = {}
    model.strategy.step_pre_backward = lambda *args, **kwargs: None
    with torch.no_grad():
        model.gauss_params["features_rest"].normal_(0, 0.3)  # view dependence matters
        fused = model.get_outputs(camera())
        model.semantic_supervision = False  # same model, colour-only render through gsplat's SH path
        plain = model.get_outputs(camera())
    assert "semantic_features" in fused and "semantic_features" not in plain
    assert fused["semantic_features"].shape == (30 // 4, 40 // 4, model.semantic_heads.feature_dim)
    torch.testing.assert_close(fused["rgb"], plain["rgb"], atol=1e-5, rtol=0)
    torch.testing.assert_close(fused["accumulation"], plain["accumulation"], atol=1e-6, rtol=0)


def test_rendered_feature_equals_gaussian_feature_under_one_opaque_gaussian() -> None:
    model = make_model(num_points=4)  # splatfacto's k-NN scale initialisation needs 4 points
    model.train()
    model.step = 6000  # full resolution
    model.optimizers = {}
    model.strategy.step_pre_backward = lambda *args, **kwargs: None
    with torch.no_grad():
        model.gauss_params["means"].zero_()
        model.gauss_params["means"][1:, 0] = 50.0  # the others far outside the view
        model.gauss_params["scales"].fill_(math.log(0.3))  # large: covers the centre pixel fully
        model.gauss_params["opacities"].fill_(20.0)  # sigmoid -> 1, alpha clamps at 0.99
        out = model.get_outputs(camera(41, 31))
        per_gaussian = model.semantic_heads.gaussian_features(
            model.gauss_params["means"], model.gauss_params["instance_features"],
            model.gauss_params["dino_features"], model.scene_box.aabb,
        )[0]  # fmt: skip
    centre = out["semantic_features"][15, 20]
    # The mean projects onto the centre pixel's centre, where alpha is gsplat's cap min(0.999, o) = 0.999.
    torch.testing.assert_close(centre, 0.999 * per_gaussian, atol=1e-5, rtol=1e-4)


def test_semantic_fields_follow_densification() -> None:
    model = make_model(num_points=50, warmup_length=0, refine_every=1, densify_grad_thresh=0.0, cull_alpha_thresh=0.1)
    model.train()
    with torch.no_grad():
        model.gauss_params["instance_features"].copy_(torch.arange(50.0)[:, None].expand(50, model.config.instance_dim))
    params = model.gauss_params
    before_instance = params["instance_features"].detach().clone()
    before_means = params["means"].detach().clone()
    optimizers = {
        name: torch.optim.Adam([param], lr=1e-3) for name, param in model.get_gaussian_param_groups().items()
        for param in param
    }  # fmt: skip
    model.optimizers = optimizers
    model.step = 10  # past the strategy's pause after an opacity reset (num_train_data + refine_every steps)
    out = model.get_outputs(camera())
    (out["rgb"].sum() + out["semantic_features"].sum()).backward()
    # Prune Gaussian 0 explicitly and let the strategy grow the others (every visible one passes grad thresh 0).
    with torch.no_grad():
        params["opacities"].fill_(0.0)  # sigmoid 0.5: kept
        params["opacities"][0] = -20.0  # below cull_alpha_thresh: pruned, with everything grown from it
    model.strategy.refine_start_iter = 0
    model.strategy_state["grad2d"] = torch.ones(50)
    model.strategy_state["count"] = torch.ones(50)
    model.step_post_backward(10)
    n = params["means"].shape[0]
    assert n > 50
    assert params["instance_features"].shape == (n, model.config.instance_dim)
    assert params["dino_features"].shape == (n, model.config.dino_code_dim)
    # Every surviving or new Gaussian carries the instance feature of the Gaussian it came from: match each to
    # its parent by the instance feature (unique per parent) and check the parent's mean is close.
    parents = params["instance_features"][:, 0].round().long()
    assert 0 not in parents.tolist(), "the pruned Gaussian's feature survived"
    assert torch.equal(params["instance_features"].detach(), before_instance[parents])
    assert (params["means"].detach() - before_means[parents]).norm(dim=-1).max() < 1.0
    assert set(parents.tolist()) == set(range(1, 50)), "every kept Gaussian keeps its feature"


@pytest.mark.parametrize("backend", ["gsplat"])
def test_gsplat_backend_refused_on_cpu(backend: str) -> None:
    model = make_model(rasterizer_backend=backend)
    model.eval()
    with pytest.raises(ValueError, match="needs a CUDA device"):
        model.get_outputs(camera())


def _record(clip_dim: int = 24, dino_dim=7) -> SemanticsRecord:
    spec = TextEncoderSpec.make("oracle", clip_dim, "oracle-category-hash-v1", seed=0, categories=("mug",))
    return SemanticsRecord("oracle", "alt_cache", clip_dim, dino_dim, True, spec)


def make_model_with_record(record: SemanticsRecord, **overrides) -> Ilov3SplatModel:
    config = Ilov3SplatModelConfig(language_field=small_language_field(), dino_code_dim=3, decoder_hidden_dim=16,
                                   decoder_hidden_layers=1, **overrides)  # fmt: skip
    points = torch.rand(50, 3) - 0.5
    return config.setup(
        scene_box=SceneBox(aabb=torch.tensor([[-1.0, -1, -1], [1, 1, 1]])),
        num_train_data=4,
        seed_points=(points, torch.zeros(50, 3)),
        metadata={SEMANTICS_METADATA_KEY: record},
    )


def test_heads_are_sized_from_the_cache_record() -> None:
    model = make_model_with_record(_record(24, 7))
    assert model.semantics_record.cache_dir_name == "alt_cache"
    assert model.decode_language(torch.zeros(3, 6), 0.1).shape == (3, 24)
    assert model.semantic_heads.dino_decoder(torch.zeros(2, 3)).shape == (2, 7)
    # the same width passed explicitly is fine; another one is one clear error at setup, before any step
    assert make_model_with_record(_record(24, 7), clip_dim=24).semantic_heads is not None
    with pytest.raises(
        SemanticConfigError,
        match=r"--pipeline.model.clip-dim 512 contradicts the semantic cache "
        r"alt_cache \(oracle, clip_dim 24\); drop the flag",
    ):
        make_model_with_record(_record(24, 7), clip_dim=512)


def test_no_cache_and_no_width_is_an_rgb_model() -> None:
    config = Ilov3SplatModelConfig(language_field=small_language_field())
    model = config.setup(scene_box=SceneBox(aabb=torch.tensor([[-1.0, -1, -1], [1, 1, 1]])), num_train_data=4,
                         seed_points=(torch.rand(20, 3), torch.zeros(20, 3)))  # fmt: skip
    assert model.semantic_heads is None and not model.has_semantics and "instance_features" not in model.gauss_params


def test_checkpoint_keeps_the_semantics_record() -> None:
    model = make_model_with_record(_record(24, 7))
    state = model.state_dict()
    assert state["_extra_state"]["semantics"]["text_encoder"]["dim"] == 24
    # a model built without metadata (e.g. the cache moved) takes the trained record from the checkpoint
    fresh = make_model_with_record(_record(24, 7))
    fresh.semantics_record = None
    fresh.load_state_dict(state, strict=False)
    assert fresh.semantics_record == _record(24, 7)
    # a scene cache rebuilt with another width refuses the checkpoint in one line
    other = make_model_with_record(_record(32, 7))
    with pytest.raises(
        SemanticConfigError,
        match="trained on cache alt_cache \\(clip_dim 24, dino_dim 7\\) but the scene's cache now has clip_dim 32",
    ):
        other.set_extra_state(state["_extra_state"])


def test_gradients_are_freed_right_after_the_optimiser_step():
    """The model's first callback after an iteration sets every group's gradients to None (what the next step's
    zero_grad does), except groups that accumulate gradients over steps."""
    from collections import defaultdict
    from types import SimpleNamespace

    from joint_models import small_joint_model
    from nerfstudio.engine.callbacks import TrainingCallbackAttributes, TrainingCallbackLocation
    from nerfstudio.engine.optimizers import Optimizers

    from ilov3splat_ns.ilov3splat_config import gaussian_optimizers
    from ilov3splat_ns.ilov3splat_model import gradient_freeing_callbacks

    model = small_joint_model("cpu", 1)
    groups = model.get_param_groups()
    config = {name: value for name, value in gaussian_optimizers().items() if name in groups}
    optimizers = Optimizers(config, groups)
    params = {name: [p for p in group if p.requires_grad] for name, group in groups.items()}
    assert {"language_grid", "semantic_mlps", "instance_features", "means"} <= set(params)
    after = TrainingCallbackLocation.AFTER_TRAIN_ITERATION

    def grads_kept(callback) -> dict:
        for group in params.values():
            for p in group:
                p.grad = torch.ones_like(p)
        callback.run_callback_at_location(7, after)
        return {name: [p.grad is not None for p in group] for name, group in params.items()}

    # the model's callbacks (no trainer: no accumulation): the first one after the iteration frees them all
    attributes = TrainingCallbackAttributes(optimizers=optimizers, grad_scaler=None, pipeline=None, trainer=None)
    first = next(c for c in model.get_training_callbacks(attributes) if after in c.where_to_run)
    assert not any(any(kept) for kept in grads_kept(first).values())
    # a group that accumulates over 2 steps keeps its gradients
    trainer = SimpleNamespace(gradient_accumulation_steps=defaultdict(lambda: 1, {"semantic_mlps": 2}))
    (callback,) = gradient_freeing_callbacks(TrainingCallbackAttributes(optimizers, None, None, trainer))
    for name, kept in grads_kept(callback).items():
        assert all(kept) if name == "semantic_mlps" else not any(kept), name
