"""A trained `ns-train ilov3splat` run as one object: what queries, evaluation, export and the viewer read.

    run = TrainedRun.load(Path("outputs/scene/ilov3splat/<timestamp>/config.yml"))
    encoder = run.text_encoder()        # the encoder the run's cache recorded: no flags, no defaults
    clustering = run.clustering()       # two-stage clustering, saved beside the checkpoint
    codes = run.language_codes()        # per-Gaussian language codes; run.decode_language(codes, scale)
    image, alpha = run.render(camera, values)   # composite any per-Gaussian values [N, C] into a camera

Consumers read nothing else of the model. The run knows its cache and text encoder from the record the model keeps
in every checkpoint (`SemanticsRecord`), and its clustering from `clustering.saved`.
"""

from __future__ import annotations

import hashlib
import json
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
from torch import Tensor

from ilov3splat_ns.clustering.saved import (
    ClusteringFileError,
    CorruptClusteringError,
    InstanceLabels,
    load_clustering,
    save_clustering,
)
from ilov3splat_ns.clustering.two_stage import ClusteringConfig, cluster_instances
from ilov3splat_ns.encoders.base import TextEncoder
from ilov3splat_ns.encoders.registry import build_text_encoder
from ilov3splat_ns.errors import Ilov3SplatError
from ilov3splat_ns.formats.cache_record import SemanticsRecord
from ilov3splat_ns.utils.checkpoints import check_checkpoint_file, register_safe_globals
from ilov3splat_ns.utils.progress import status

METHOD_NAME = "ilov3splat"
METHOD_NAMES = (METHOD_NAME, "ilov3splat-short")
"""The methods whose runs carry the semantic heads (`ilov3splat_config`: the method and its short variant)."""


class RunError(Ilov3SplatError):
    """A run cannot be opened for queries (no config, no checkpoint, another method, no semantic heads)."""


def _checkpoint_fingerprint(path: Path) -> str:
    stat = path.stat()
    return f"{path.name}:{stat.st_size}:{int(stat.st_mtime)}"


class TrainedRun:
    """An ilov3splat pipeline in eval mode with its checkpoint, semantics record and saved clustering.

    Args:
        pipeline: the loaded (or live, during training) nerfstudio pipeline.
        checkpoint: the loaded checkpoint file; None for a live pipeline (its clustering is kept in memory).
        config_path: the run's config.yml, when loaded from disk.
    """

    def __init__(self, pipeline, checkpoint: Optional[Path] = None, config_path: Optional[Path] = None) -> None:
        self.pipeline = pipeline
        self._model = pipeline.model
        self.checkpoint = checkpoint
        self.config_path = config_path
        self._clusterings: Dict[str, InstanceLabels] = {}
        self._text_encoders: Dict[Optional[str], TextEncoder] = {}
        self._lineage = f"trained-run-{id(self)}"  # this run's name for the model's lineage (follow_densification)
        self._following = False
        self._followers: List[Callable[[Tensor], None]] = []
        self._jobs = 0
        if not getattr(self._model, "has_semantics", False):
            where = config_path or "this run"
            raise RunError(f"{where}: the run has no semantic heads (trained with --pipeline.model.semantics False, "
                           f"without a semantic cache, or by another method); train ilov3splat on a scene with a "
                           f"semantic cache first")  # fmt: skip

    # ---------------------------------------------------------------------------------------------------------
    # Opening

    @classmethod
    def load(cls, config_path: Path) -> "TrainedRun":
        """Open a run from its config.yml (latest checkpoint), from any working directory."""
        config_path = Path(config_path)
        if not config_path.is_file():
            raise RunError(f"--load-config {config_path}: no such file; pass a run's config.yml")
        checkpoint_dir = config_path.parent / "nerfstudio_models"
        checkpoints = run_checkpoints(checkpoint_dir)
        if not checkpoints:
            raise RunError(f"{checkpoint_dir}: no checkpoint (step-*.ckpt); train the run (or let it save) first")
        method = _method_name(config_path)
        if method not in METHOD_NAMES:
            raise RunError(f"--load-config {config_path}: a {method!r} run has no instance or language features; "
                           f"train with `ns-train {METHOD_NAME}`")  # fmt: skip
        from nerfstudio.utils.eval_utils import eval_setup

        check_checkpoint_file(checkpoints[-1])  # the one nerfstudio loads: a damaged file is one line, not torch's
        register_safe_globals()  # nerfstudio's checkpoints hold numpy scalars (weights-only loading)

        def locate(config):
            return resolve_run_paths(config, config_path)

        _, pipeline, checkpoint, _ = eval_setup(config_path, test_mode="test", update_config_callback=locate)
        return cls(pipeline, Path(checkpoint), config_path)

    @property
    def scene_dir(self) -> Path:
        """The scene folder the run was trained on."""
        data = Path(self.pipeline.datamanager.dataparser.config.data)
        return data if data.is_dir() else data.parent

    @property
    def data_path(self) -> Path:
        """The run's --data (absolute: a relative one is resolved when the run is opened)."""
        return Path(self.pipeline.datamanager.dataparser.config.data).absolute()

    @property
    def semantics(self) -> SemanticsRecord:
        """The cache and text encoder the run was trained with (from its checkpoint)."""
        record = self._model.semantics_record
        if record is None:
            raise RunError("the run carries no semantics record (trained with explicit widths and no cache); "
                           "retrain on a scene with a semantic cache")  # fmt: skip
        return record

    def text_encoder(self, weights: Optional[str] = None) -> TextEncoder:
        """The text encoder matching the run's language targets (built once); `weights` overrides a CLIP tag."""
        if weights not in self._text_encoders:
            self._text_encoders[weights] = build_text_encoder(self.semantics.text_encoder, self.device, weights)
        return self._text_encoders[weights]

    @property
    def device(self) -> torch.device:
        return self._model.device

    # ---------------------------------------------------------------------------------------------------------
    # Per-Gaussian values

    @property
    def num_gaussians(self) -> int:
        return int(self._model.num_points)

    @property
    def means(self) -> Tensor:
        """[N, 3] Gaussian means in the dataparser's (training) frame."""
        return self._model.means.detach()

    @property
    def opacities(self) -> Tensor:
        """[N] opacities in [0, 1]."""
        return torch.sigmoid(self._model.opacities.detach()).squeeze(-1)

    @property
    def instance_features(self) -> Tensor:
        """[N, instance_dim] learned instance features."""
        return self._model.instance_features.detach()

    def language_codes(self, indices: Optional[Tensor] = None) -> Tensor:
        """[N, code_dim] per-Gaussian language codes ([M] `indices` only, when given)."""
        return self._model.language_codes(indices)

    def decode_language(self, codes: Tensor, scale: float) -> Tensor:
        """[M, clip_dim] unit embeddings of codes [M, code_dim] at a tile scale."""
        return self._model.decode_language(codes, scale)

    def gaussian_parameters(self, index: Optional[Tensor] = None) -> Dict[str, Tensor]:
        """CPU copies of the 3DGS parameters (means, scales, quats, opacities logits [n], features_dc,
        features_rest) of the Gaussians `index` (bool [N] or int [n]; all when None), for PLY export."""
        names = ("means", "scales", "quats", "opacities", "features_dc", "features_rest")
        params = {name: self._model.gauss_params[name].detach() for name in names}
        if index is not None:
            index = index.to(self.device)
            params = {name: value[index] for name, value in params.items()}
        params["opacities"] = params["opacities"].squeeze(-1)
        return {name: value.cpu() for name, value in params.items()}

    def splat_parameters(self, index: Optional[Tensor] = None) -> Dict[str, Optional[Tensor]]:
        """What nerfstudio's `ns-export gaussian-splat` writes of the Gaussians `index` (bool [N] or int [n]; all
        when None), as CPU tensors: means [n, 3], scales [n, 3] (log), quats [n, 4] (wxyz), opacities [n] (logits),
        sh_dc [n, 3] (splatfacto's shs_0: the DC coefficients, or RGB2SH of the colours at SH degree 0) and sh_rest
        [n, K, 3] (None at SH degree 0, where ns-export writes no f_rest)."""
        params = self.gaussian_parameters(index)
        if int(self._model.config.sh_degree) > 0:
            sh_dc, sh_rest = params["features_dc"], params["features_rest"]
        else:
            from nerfstudio.models.splatfacto import RGB2SH

            sh_dc, sh_rest = RGB2SH(torch.sigmoid(params["features_dc"])), None
        return {"means": params["means"], "scales": params["scales"], "quats": params["quats"],
                "opacities": params["opacities"], "sh_dc": sh_dc, "sh_rest": sh_rest}  # fmt: skip

    def subset_checkpoint(self, keep: Tensor) -> Dict:
        """The loaded checkpoint (a live pipeline: its current state, without optimisers) with only the Gaussians
        `keep` (bool [N]): every per-Gaussian tensor of the model (`gauss_params.*`: the 3DGS parameters, instance
        and DINO features) and of their optimisers' state (Adam's moments) indexed; everything else (the language hash grid and MLPs, functions of position; the camera
        optimiser; schedulers; the step) as saved. nerfstudio's eval_setup (ns-viewer, ns-render, ns-eval) resizes
        the Gaussians to the checkpoint's, so the result loads as any run."""
        keep = keep.detach().cpu().bool()
        if self.checkpoint is not None:
            register_safe_globals()
            state = torch.load(self.checkpoint, map_location="cpu", weights_only=True)
        else:  # a live pipeline (the viewer during training): its current state, as the trainer would save it
            state = {"step": int(getattr(self._model, "step", 0)), "optimizers": {}, "schedulers": {}, "scalers": {},
                     "pipeline": {k: v.detach().cpu() for k, v in self.pipeline.state_dict().items()}}  # fmt: skip
        prefix = "_model.gauss_params."
        names = [key[len(prefix) :] for key in state["pipeline"] if key.startswith(prefix)]
        count = int(state["pipeline"][prefix + "means"].shape[0])
        if keep.shape != (count,):
            raise RunError(f"{self.checkpoint}: holds {count} Gaussians, the mask has {tuple(keep.shape)}")
        for name in names:
            state["pipeline"][prefix + name] = state["pipeline"][prefix + name][keep].clone()
        for name in names:
            optimizer = state.get("optimizers", {}).get(name)
            for moments in (optimizer or {}).get("state", {}).values():
                for key, value in moments.items():
                    if isinstance(value, Tensor) and value.ndim > 0 and value.shape[0] == count:
                        moments[key] = value[keep].clone()
        return state

    def dataparser_transform(self) -> Tuple[np.ndarray, float]:
        """nerfstudio's ([3, 4] [R | t], scale) with x_train = scale * (R @ x_scene + t)."""
        outputs = self.pipeline.datamanager.train_dataparser_outputs
        return outputs.dataparser_transform.cpu().double().numpy(), float(outputs.dataparser_scale)

    def gaussians_in_scene_frame(self) -> np.ndarray:
        """[N, 3] Gaussian means mapped back to the scene's own world frame (undoing the dataparser transform)."""
        outputs = self.pipeline.datamanager.train_dataparser_outputs
        transform = outputs.dataparser_transform.cpu().double().numpy()  # [3, 4]
        means = self.means.cpu().double().numpy() / float(outputs.dataparser_scale)
        return (means - transform[:, 3]) @ transform[:, :3]  # rotation is orthonormal: inverse = transpose

    # ---------------------------------------------------------------------------------------------------------
    # Rendering

    def render(self, camera, values: Tensor) -> Tuple[Tensor, Tensor]:
        """Composite per-Gaussian values [N, C] into one camera: ([H, W, C], alpha [H, W, 1])."""
        return self._model.render_channels(camera, values)

    @torch.no_grad()
    def render_rgb(self, camera, keep: Optional[Tensor] = None) -> Dict[str, Tensor]:
        """The model's render of one camera (rgb [H, W, 3], accumulation [H, W, 1], depth [H, W, 1], background
        [H, W, 3]) of all Gaussians, or of the Gaussians `keep` (bool [N]) only, as if the others were removed."""
        if keep is None:
            outputs = self._model.get_outputs(camera.to(self.device))
        else:
            outputs = self._model.get_outputs_of_subset(camera, keep)
        return {name: outputs[name] for name in ("rgb", "accumulation", "depth", "background")
                if outputs.get(name) is not None}  # fmt: skip

    def eval_views(self) -> List[Tuple[str, object]]:
        """(image stem, camera) of each eval view."""
        return self.views("eval")

    def views(self, split: str = "eval") -> List[Tuple[str, object]]:
        """(image stem, camera) of each view of a split: "eval", "train" or "all" (train, then eval)."""
        return pipeline_views(self.pipeline, split)

    def train_views(self) -> List[Tuple[str, object]]:
        """(image stem, camera) of each training view."""
        return self.views("train")

    # ---------------------------------------------------------------------------------------------------------
    # The saved clustering

    def clustering_path(self) -> Optional[Path]:
        """Where the clustering of this checkpoint is saved (None for a live pipeline)."""
        return self.checkpoint.with_suffix(".instances.npz") if self.checkpoint is not None else None

    def clustering(self, config=None, rebuild: bool = False) -> InstanceLabels:
        """The two-stage clustering of this checkpoint with `config` (a ClusteringConfig), saved beside it.

        The file records the checkpoint's fingerprint and the settings; a file of another checkpoint or setting,
        or an unreadable one, is rebuilt. A live pipeline (the viewer during training) keeps it in memory.
        """
        config = config or ClusteringConfig()
        source, key = clustering_key(self.checkpoint, config)
        self.follow_gaussians()
        if key in self._clusterings and not rebuild:
            return self._clusterings[key]
        path = self.clustering_path()
        if path is not None and path.exists() and not rebuild:
            try:
                result = load_clustering(path, key, self.num_gaussians)
                self._clusterings[key] = result
                return result
            except CorruptClusteringError as err:
                print(f"notice: {err}", file=sys.stderr)  # a derived file: rebuilt, never a dead end
            except ClusteringFileError:
                pass  # another checkpoint or setting, rebuilt below
        with status(f"Clustering {self.num_gaussians} Gaussians into instances (once per checkpoint)"):
            result = cluster_instances(self.instance_features.cpu(), self.means.cpu(), self.opacities.cpu(), config)
        result.parameters, result.source = asdict(config), source
        if path is not None:
            try:
                save_clustering(path, result, key)
            except OSError as err:  # a read-only or full run folder still answers queries
                print(f"notice: cannot save the clustering to {path} ({err.strerror or err}); it is kept in memory "
                      f"for this command", file=sys.stderr)  # fmt: skip
        self._clusterings[key] = result
        return result

    # ---------------------------------------------------------------------------------------------------------
    # A live run (the viewer during training): the clustering follows densification

    @property
    def step(self) -> int:
        """The model's training step (a live run's current step)."""
        return int(getattr(self._model, "step", 0))

    @property
    def semantic_start_step(self) -> int:
        """The step at which the run's semantic losses start (the instance features mean nothing before it)."""
        return int(self._model.config.semantic_start_step)

    def follow_densification(self, on_change: Optional[Callable[[Tensor], None]] = None) -> None:
        """Keep this live run's clusterings valid while training densifies and prunes the Gaussians: from now on
        `follow_gaussians` gives every Gaussian its ancestor's labels (split and duplicated Gaussians inherit their
        parent's instance, pruned ones drop out). `on_change(lineage [N])` is called with each change, for
        anything else the caller indexes by Gaussian (`lineage[i]`: the index of Gaussian i's ancestor among the
        Gaussians of the previous change). Call it where the Gaussians hold still (see `follow_gaussians`)."""
        if on_change is not None:
            self._followers.append(on_change)
        if not self._following:
            self._following = True
            self._model.start_lineage(self._lineage)

    def follow_gaussians(self) -> bool:
        """Map the clusterings (and the followers' values) to the current Gaussians if training changed them since
        the last call; True when it did. Only after `follow_densification`. Call it where the Gaussians hold still:
        on the training thread between iterations, or holding the trainer's train lock."""
        if not self._following:
            return False
        lineage = self._model.follow_lineage(self._lineage)
        if lineage is None:
            stale = [key for key, found in self._clusterings.items() if found.labels.shape[0] != self.num_gaussians]
            for key in stale:  # the Gaussians were replaced, not densified (a checkpoint loaded): re-cluster
                del self._clusterings[key]
            if stale:
                self._model.start_lineage(self._lineage)
            return False
        lineage = lineage.cpu()
        means = self.means.cpu()
        for key, found in self._clusterings.items():
            self._clusterings[key] = found.follow(lineage, means)
        for on_change in self._followers:
            on_change(lineage)
        return True

    def begin_clustering(self, config=None) -> "ClusteringJob":
        """A clustering of the Gaussians as they are now (copies of their features, means and opacities), to be
        computed anywhere (`ClusteringJob.compute`, seconds to minutes: training may go on meanwhile) and installed
        with `finish_clustering`. Call it where the Gaussians hold still."""
        config = config or ClusteringConfig()
        self._jobs += 1
        name = f"{self._lineage}-job-{self._jobs}"
        self._model.start_lineage(name)
        return ClusteringJob(config, self.instance_features.cpu().clone(), self.means.cpu().clone(),
                             self.opacities.cpu().clone(), name, self.step)  # fmt: skip

    def finish_clustering(self, job: "ClusteringJob") -> InstanceLabels:
        """Install a computed `ClusteringJob` as this run's clustering with its settings, mapped to the current
        Gaussians (what densification did since it began). Call it where the Gaussians hold still."""
        assert job.result is not None, "compute the job first"
        self.follow_gaussians()
        lineage = self._model.follow_lineage(job.lineage)
        self._model.stop_lineage(job.lineage)
        result = job.result if lineage is None else job.result.follow(lineage.cpu(), self.means.cpu())
        if result.labels.shape[0] != self.num_gaussians:
            raise RunError("the Gaussians were replaced while clustering them (a checkpoint loaded); cluster again")
        self._clusterings[clustering_key(self.checkpoint, job.config)[1]] = result
        return result


@dataclass
class ClusteringJob:
    """A live run's clustering of its Gaussians as they were at `step` (`TrainedRun.begin_clustering`)."""

    config: ClusteringConfig
    """The clustering settings."""
    features: Tensor
    """[N, instance_dim] the instance features at `step` (a copy: training goes on)."""
    means: Tensor
    """[N, 3] the means at `step`."""
    opacities: Tensor
    """[N] the opacities at `step`."""
    lineage: str
    """The model's lineage started at `step` (maps the result to the Gaussians when it is installed)."""
    step: int
    """The training step of the snapshot."""
    result: Optional[InstanceLabels] = None
    """The clustering, once computed."""

    def compute(self) -> InstanceLabels:
        """Run the two-stage clustering on the snapshot (touches nothing of the model: any thread, any time)."""
        # no spinner: this runs beside the trainer's own console output (the viewer's status line says it)
        result = cluster_instances(self.features, self.means, self.opacities, self.config)
        result.parameters, result.source = asdict(self.config), "live"
        self.result = result
        return result


def clustering_key(checkpoint: Optional[Path], config: ClusteringConfig) -> Tuple[str, str]:
    """(source, key) of the clustering of `checkpoint` (None: a live pipeline) with `config`: the checkpoint's
    fingerprint and the key a saved clustering (step-*.instances.npz) must carry to be read for it."""
    source = _checkpoint_fingerprint(checkpoint) if checkpoint is not None else "live"
    key = hashlib.sha256(json.dumps({"checkpoint": source, "config": asdict(config)}, sort_keys=True,
                                    default=str).encode()).hexdigest()  # fmt: skip
    return source, key


def pipeline_views(pipeline, split: str = "eval") -> List[Tuple[str, object]]:
    """(image stem, camera) of each view of a pipeline's split: "eval", "train" or "all" (train, then eval); also for
    a pipeline without semantic heads (the viewer's view list)."""
    manager = pipeline.datamanager
    datasets = {"train": [manager.train_dataset], "eval": [manager.eval_dataset],
                "all": [manager.train_dataset, manager.eval_dataset]}[split]  # fmt: skip
    out = []
    for dataset in datasets:
        if dataset is None:
            continue
        names = [Path(f).stem for f in dataset._dataparser_outputs.image_filenames]
        out.extend((names[i], dataset.cameras[i : i + 1]) for i in range(len(names)))
    return out


def _method_name(config_path: Path) -> str:
    """The method of a saved run, read from config.yml without building it."""
    for line in config_path.read_text(encoding="utf8", errors="replace").splitlines():
        if line.startswith("method_name:"):
            return line.split(":", 1)[1].strip().strip("'\"")
    return "unknown"


def run_checkpoints(folder: Path) -> List[Path]:
    """step-*.ckpt of a folder by step, last = the one nerfstudio's eval_setup loads."""
    found = []
    for path in Path(folder).glob("step-*.ckpt"):
        try:
            found.append((int(path.name[len("step-") : -len(".ckpt")]), path))
        except ValueError:
            continue
    return [path for _, path in sorted(found)]


def _recorded_run_parts(config) -> Tuple[str, str, str]:
    """(experiment, method, timestamp): the folders nerfstudio made above config.yml when it saved the run."""
    return str(config.experiment_name), str(config.method_name), str(config.timestamp)


def resolve_run_paths(config, config_path: Path):
    """Open a saved run from the folder its config.yml is in, from any working directory.

    nerfstudio finds the checkpoints through the paths the config recorded (output_dir/experiment/method/timestamp),
    so a copied run would load the original's checkpoints, or none when copied under another name; here they come
    from config.yml's own folder, with a notice when the record points elsewhere. A relative `--data` (stored as
    typed, relative to the directory training ran in) is made absolute: tried from that directory (known from a
    relative output_dir when the run is where it was saved), then the run's ancestors, then here, never taking the
    folders nerfstudio made for the run (an experiment name or timestamp equal to the data's name).
    """
    run_dir = config_path.resolve().parent
    saved_output = Path(config.output_dir)
    parts = _recorded_run_parts(config)
    in_place = len(run_dir.parents) >= 3 and (run_dir.parent.parent.name, run_dir.parent.name, run_dir.name) == parts
    recorded = saved_output.joinpath(*parts)
    if (saved_output.is_absolute() and recorded.resolve() != run_dir) or not in_place:
        print(f"notice: {config_path}: the run was saved as {recorded}; it is opened from {run_dir} (this folder's "
              f"checkpoints)", file=sys.stderr)  # fmt: skip
    output_dir = run_dir.parents[2] if in_place else run_dir.parent
    config.output_dir = output_dir
    config.relative_model_dir = run_dir / Path(config.relative_model_dir)  # absolute: get_checkpoint_dir is here
    datamanager = config.pipeline.datamanager
    data = datamanager.data if datamanager.data is not None else datamanager.dataparser.data
    if data is not None and not Path(data).is_absolute():
        candidates = []
        if in_place and not saved_output.is_absolute():  # where training ran
            depth = len(saved_output.parts)
            candidates.append(output_dir.parents[depth - 1] if depth else output_dir)
        candidates += [*run_dir.parents, Path.cwd()]
        made = {run_dir, run_dir.parent, run_dir.parent.parent} if in_place else {run_dir}
        found = next((folder / data for folder in candidates
                      if (folder / data).exists() and (folder / data).resolve() not in made), None)  # fmt: skip
        if found is None:
            raise RunError(f"{config_path}: the run's data path '{data}' is relative and exists neither beside the "
                           f"run nor here; run the command from the folder training ran in, or make 'data' "
                           f"absolute in {config_path.name}")  # fmt: skip
        datamanager.data = datamanager.dataparser.data = found.resolve()
    return config


def check_run_for_nerfstudio(argv: Sequence[str]) -> None:
    """Under ns-eval / ns-viewer / ns-render (nerfstudio's eval_setup, which loads the checkpoints the config
    recorded): refuse, in one line, a run whose record points away from its config.yml's folder (a copy would load
    the original's checkpoints, or fail on "no checkpoint directory"), and a damaged latest checkpoint."""
    config_path = _flag_path(argv, "--load-config")
    if config_path is None or not config_path.is_file():
        return
    import yaml

    config = yaml.load(config_path.read_text(encoding="utf8"), Loader=yaml.Loader)
    if not hasattr(config, "get_checkpoint_dir"):
        return
    recorded = Path(config.get_checkpoint_dir())
    own = config_path.parent / Path(config.relative_model_dir)
    if recorded.resolve() != own.resolve():
        state = "another run's checkpoints" if recorded.is_dir() else "no checkpoint"
        raise RunError(f"{config_path}: records its checkpoints at {recorded}, not beside it in {own} (a copied or "
                       f"moved run): nerfstudio would load {state}; open it with the ilov3splat-* tools, which read "
                       f"this folder, or set output_dir, experiment_name and timestamp in {config_path.name} to where "
                       f"it is now")  # fmt: skip
    checkpoints = run_checkpoints(own)
    if checkpoints:
        check_checkpoint_file(checkpoints[-1])


def _flag_path(argv: Sequence[str], flag: str) -> Optional[Path]:
    """The value of `--flag VALUE` or `--flag=VALUE` (tyro accepts both)."""
    for i, arg in enumerate(argv):
        if arg == flag and i + 1 < len(argv):
            return Path(argv[i + 1])
        if arg.startswith(flag + "="):
            return Path(arg.split("=", 1)[1])
    return None
