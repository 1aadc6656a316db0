"""The "Ilov3Splat" panel of the Nerfstudio viewer: text queries, click to select, export (docs/method.md §6).

The Ilov3Splat pipeline owns one `QueryPanel` (an attribute, so nerfstudio's viewer finds its elements and installs
them in the Control tab, in `ns-train ilov3splat --vis viewer` and in `ns-viewer --load-config RUN/config.yml`);
its outputs reach the viewer's renders through the model's `camera_output_hook`. The panel reads the run only
through `TrainedRun` and answers queries with `answer_queries`, the function behind `ilov3splat-query`, with the
same defaults (`SelectionConfig`): a query typed here selects the same instances as on the command line.

A query is answered once per Gaussian; each frame then costs one extra five-channel rasterisation
(`ilov3splat_ns.viewer.outputs`), whatever the number of queries and instances. Without a query (or click) the
model's outputs are the RGB model's, unchanged.

*Hide selection* / *Show only selection* render the scene without, or with only, the selected instances (the model's
`get_outputs_of_subset` through `TrainedRun.render_rgb`, replacing the RGB model's outputs in `camera_outputs`, the
hook the pipeline installs); *Save edited scene* writes what `ilov3splat-edit` writes (`editing.scene_edit`).

Threading (docs/usage.md, "During training"): nerfstudio would call the elements' callbacks holding the trainer's
train lock, which training takes for every iteration and the viewer for every frame. The panel takes its callbacks
back (`_take_callbacks`): a callback only queues its action for the panel's one worker thread (an edit made while an
answer is computed replaces the queued one), so the controls answer at once. The worker reads the model only where
the Gaussians hold still (`_still`): on the training thread between two iterations while training runs (a training
callback of the pipeline), else under the train lock; the clustering itself runs on a copy of the Gaussians, off both,
while training goes on. A clustering made during training follows the Gaussians through densification
(`TrainedRun.follow_densification`): split and duplicated Gaussians inherit their parent's instance, pruned ones drop
out, and the answer's masks and per-Gaussian channels follow with it. While a query is answered, the panel clusters
and answers again in the background once its clustering is `live_refresh_steps` steps and `live_refresh_seconds`
old (the features keep training: an early "no match" becomes the object), without a button press.
"""

from __future__ import annotations

import sys
import threading
import time
import traceback
from contextlib import nullcontext
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence

import numpy as np
import torch
from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackLocation
from nerfstudio.viewer.viewer_elements import (
    ViewerButton,
    ViewerCheckbox,
    ViewerClick,
    ViewerControl,
    ViewerDropdown,
    ViewerElement,
    ViewerSlider,
    ViewerText,
)
from torch import Tensor

from ilov3splat_ns.clustering.two_stage import ClusteringConfig
from ilov3splat_ns.editing.scene_edit import EditError, plan_from_selection, write_edited_scene
from ilov3splat_ns.errors import Ilov3SplatError
from ilov3splat_ns.query.export import instance_colors, write_mask_png
from ilov3splat_ns.query.relevancy import (
    CANONICAL_NEGATIVES,
    SelectionConfig,
    default_scales,
    lerf_relevancy,
    representative_indices,
)
from ilov3splat_ns.query.scene_query import QueryResult, answer_queries, gaussian_relevancy, write_json
from ilov3splat_ns.trained_run import RunError, TrainedRun, pipeline_views
from ilov3splat_ns.utils.io import file_slug
from ilov3splat_ns.viewer.outputs import (
    compose_outputs,
    gaussian_values,
    instance_along_ray,
    normalised_relevancy,
    selected_pixels,
)

NO_VIEW = "(free camera)"
NO_QUERY = "type a query (e.g. red ball), or press Cluster instances / Click to select"
TOP_MATCHES = 3
"""Text matches shown for a clicked instance."""
DEFAULTS = SelectionConfig()
"""The sliders start at `ilov3splat-query`'s settings (relative threshold, floor, instance level)."""
LIVE_REFRESH_STEPS = 100
"""During training, an answered query is clustered and answered again (in the background) once its clustering is this
many training steps old..."""
LIVE_REFRESH_SECONDS = 30.0
"""...and this many seconds: a fast GPU run re-clusters at most this often (a clustering costs seconds of CPU)."""
SCHEDULES_ITSELF = frozenset({"query", "negatives", "threshold", "min_score", "auto_scale", "scale", "cluster",
                              "select"})  # fmt: skip
"""Elements whose actions read the model in steps of their own (`_still`); the worker runs any other element's
action as a whole where the Gaussians hold still."""


def split_queries(text: str) -> List[str]:
    """The comma-separated queries of a text box, stripped, empty ones dropped."""
    return [part.strip() for part in text.split(",") if part.strip()]


class _PanelControl(ViewerControl):
    """nerfstudio hands every ViewerControl the viewer once it is built; the panel needs it for the pipeline, the
    run folder, the step, the lock and pointer clicks."""

    def __init__(self, panel: "QueryPanel") -> None:
        self._panel = panel

    def _setup(self, viewer) -> None:
        super()._setup(viewer)
        self._panel._on_viewer(viewer)


class QueryPanel(torch.nn.Module):
    """The viewer panel and its query state. A Module without parameters (nothing enters the checkpoint), so that
    nerfstudio's viewer looks inside it for elements; they are installed in the order of their attribute names."""

    def __init__(self) -> None:
        super().__init__()
        self._run: Optional[TrainedRun] = None
        self._run_error: Optional[str] = None
        self._viewer = None
        self._lock = threading.RLock()
        self._results: List[QueryResult] = []
        self._clicked = -1  # instance id picked by a click, -1 = none
        self._clustered_at = ""  # which step / checkpoint the clustering reflects
        self._values: Optional[Tensor] = None  # [N, 5] per-Gaussian channels (viewer.outputs)
        self._show_selection = False  # a query or a click is set: relevancy and selection are shown
        self._history: List[str] = []
        self._last_view: Optional[Dict] = None  # camera and selected pixels of the last frame (for the export)
        self._clustered_step: Optional[int] = None  # live: the training step the clustering was made at
        self._clustered_time = 0.0  # live: when that clustering was installed (time.monotonic)
        self._refresh_asked: Optional[int] = None  # live: the step a background refresh was last queued at
        self.live_refresh_steps = LIVE_REFRESH_STEPS
        """Live: steps after which an answered query's clustering is made again in the background."""
        self.live_refresh_seconds = LIVE_REFRESH_SECONDS
        """Live: and the seconds (both must have passed)."""
        self._answered: Optional[tuple] = None  # the settings of the answer shown (`_query_settings`)
        self._following = False  # live: the run's clusterings and the panel's values follow densification
        self._wake = threading.Condition()  # guards the worker's requests and the jobs waiting for a still model
        self._requests: Dict[str, Callable[[], Any]] = {}  # queued actions by element, oldest first
        self._busy = False  # the worker runs an action
        self._worker: Optional[threading.Thread] = None
        self._still_jobs: List["_Job"] = []  # run by the training callback between two iterations
        self._training_ended = False
        self._local = threading.local()  # .still: this thread runs where the Gaussians hold still
        self.viewer_control = _PanelControl(self)
        elements: Dict[str, ViewerElement] = {
            "view": ViewerDropdown("Go to eval view", NO_VIEW, [NO_VIEW], cb_hook=lambda e: self.go_to_view(e.value),
                                   hint="Move the camera to an eval view (to compare with its image)"),
            "query": ViewerText("Query", "", cb_hook=lambda _: self.update_query(),
                                hint="Comma-separated text queries, e.g. red ball, blue box"),
            "negatives": ViewerText("Negatives", "", cb_hook=lambda _: self.update_query(),
                                    hint="Comma-separated negative prompts: instances closer to one of them are "
                                         "dropped; the canonical negatives (" + ", ".join(CANONICAL_NEGATIVES)
                                         + ") always apply"),
            "threshold": ViewerSlider("Relative threshold", DEFAULTS.threshold, 0.0, 1.0, 0.01,
                                      cb_hook=lambda _: self.update_query(),
                                      hint="Keep instances scoring at least this times the best instance"),
            "min_score": ViewerSlider("Absolute floor", DEFAULTS.min_score, 0.0, 1.0, 0.01,
                                      cb_hook=lambda _: self.update_query(),
                                      hint="Instances below this mean relevancy never match (0.5 is a tie with "
                                           "the canonical negatives)"),
            "auto_scale": ViewerCheckbox("Auto scale", True, cb_hook=lambda _: self.update_query(),
                                         hint="Sweep 20 tile scales in [0.05, 0.5] per query; off: the Scale slider"),
            "scale": ViewerSlider("Scale", 0.1, 0.05, 0.5, 0.01, cb_hook=lambda _: self._scale_changed(),
                                  hint="Fixed tile scale of the language field (when Auto scale is off)"),
            "cluster": ViewerButton("Cluster instances", cb_hook=lambda _: self.cluster(rebuild=self.live)),
            "click": ViewerButton("Click to select", cb_hook=lambda _: self._arm_click()),
            "clear": ViewerButton("Clear", cb_hook=lambda _: self.clear()),
            "export": ViewerButton("Export selection", cb_hook=lambda _: self.export()),
            "status": ViewerText("Status", NO_QUERY, disabled=True, hint="Instances found, scores, Gaussian counts"),
            "matches": ViewerText("Clicked instance", "", disabled=True,
                                  hint="Best text matches of the clicked instance (query history, scene categories)"),
            "exported": ViewerText("Exported to", "", disabled=True, hint="Where Export selection wrote"),
        }  # fmt: skip
        self._elements = elements
        self._actions = {name: element.cb_hook for name, element in elements.items()}  # before nerfstudio wraps them
        for index, (name, element) in enumerate(elements.items()):
            setattr(self, f"element_{index:02d}_{name}", element)  # nerfstudio installs them sorted by name
        self._init_editing()

    # ---------------------------------------------------------------------------------------------------------
    # The run

    def attach(self, run: TrainedRun) -> None:
        """Answer queries on `run` (the viewer attaches the pipeline it shows by itself)."""
        self._run, self._run_error = run, None

    @property
    def live(self) -> bool:
        """Whether the panel runs in the viewer of a training run (the Gaussians keep changing)."""
        return self._viewer is not None and getattr(self._viewer, "trainer", None) is not None

    def _on_viewer(self, viewer) -> None:
        self._viewer = viewer
        self._take_callbacks()
        if not getattr(viewer.pipeline.model, "has_semantics", False):
            self._open_run()  # says "no semantic heads" in the status line right away
        views = [NO_VIEW] + [stem for stem, _ in self._eval_cameras()]
        self._elements["view"].set_options(views)  # type: ignore[attr-defined]

    def _eval_cameras(self) -> List[tuple]:
        if self._run is not None:
            return self._run.eval_views()
        return pipeline_views(self._viewer.pipeline, "eval") if self._viewer is not None else []

    def go_to_view(self, stem: str) -> None:
        """Move every connected browser's camera to the eval view `stem` (pose and vertical field of view)."""
        import viser.transforms as vtf
        from nerfstudio.viewer.viewer import VISER_NERFSTUDIO_SCALE_RATIO

        cameras = dict(self._eval_cameras())
        if self._viewer is None or stem not in cameras:
            return
        camera = cameras[stem]
        c2w = camera.camera_to_worlds[0].cpu().numpy()
        rotation = vtf.SO3.from_matrix(c2w[:3, :3]) @ vtf.SO3.from_x_radians(np.pi)  # OpenGL -> viser's OpenCV
        fov = float(2 * np.arctan(float(camera.height[0]) / (2 * float(camera.fy[0]))))
        for client in self._viewer.viser_server.get_clients().values():
            with client.atomic():
                client.camera.fov = fov
                client.camera.wxyz = rotation.wxyz
                client.camera.position = c2w[:3, 3] * VISER_NERFSTUDIO_SCALE_RATIO

    def _open_run(self) -> Optional[TrainedRun]:
        if self._run is not None or self._viewer is None:
            return self._run
        run_dir = Path(self._viewer.log_filename).parent
        checkpoint = None
        if not self.live:  # ns-viewer: the checkpoint it loaded (its latest), to find the saved clustering
            saved = sorted((run_dir / "nerfstudio_models").glob("step-*.ckpt"))
            wanted = run_dir / "nerfstudio_models" / f"step-{int(getattr(self._viewer, 'step', 0)):09d}.ckpt"
            checkpoint = wanted if wanted.exists() else (saved[-1] if saved else None)
        try:
            self._run = TrainedRun(self._viewer.pipeline, checkpoint, run_dir / "config.yml")
        except RunError as err:
            self._run_error = f"no semantic heads: {err}"
            self._set("status", self._run_error)
        return self._run

    def _set(self, name: str, text: str) -> None:
        self._elements[name].value = text  # type: ignore[attr-defined]

    def _get(self, name: str):
        return self._elements[name].value  # type: ignore[attr-defined]

    def _step_label(self) -> str:
        if self.live:
            trainer = getattr(self._viewer, "trainer", None)
            return f"step {int(getattr(trainer, 'step', 0) or getattr(self._viewer, 'step', 0))}"
        run = self._run
        return run.checkpoint.stem if run is not None and run.checkpoint is not None else "this checkpoint"

    # ---------------------------------------------------------------------------------------------------------
    # Actions (element callbacks; tests call them directly)

    def cluster(self, rebuild: bool = False):
        """Run (or load the saved) clustering of this checkpoint; during training `rebuild` re-runs it on the
        current Gaussians (in the background: training goes on) and answers the query again with it. Returns the
        clustering, or None without semantic heads."""
        with self._lock:
            return self._with_clustering(self._after_clustering if rebuild else self._shown, rebuild)

    def update_query(self) -> List[QueryResult]:
        """Answer the Query box with the panel's settings (the same call as `ilov3splat-query`)."""
        with self._lock:
            if not split_queries(self._get("query")):
                self._still(self._forget_query)
                return []
            if self._clustering_current() and self._query_settings() == self._answered:
                return self._results  # answered already (e.g. the queued edit of keys typed while it was answered)
            run = self._open_run()
            if run is not None:
                run.text_encoder()  # built here, not where training waits (CLIP loads its weights once)
            return self._with_clustering(lambda _: self._answer_box()) or []

    # ---------------------------------------------------------------------------------------------------------
    # The clustering during training, and where the model is read

    def _with_clustering(self, action: Callable[[Any], Any], rebuild: bool = False) -> Any:
        """`action(clustering)` where the Gaussians hold still, with the clustering queries are answered with: the
        saved one of a checkpoint; during training the one made earlier (it follows densification) unless
        `rebuild`, or none was made, or it was made before the semantic losses started and they have since; then
        a new one of the current Gaussians, computed off the lock while training goes on. None without a run."""
        run = self._open_run()
        if run is None:
            self._set("status", self._run_error or "no run attached")
            return None
        if not self.live:
            return self._still(lambda: action(self._cluster_checkpoint(run, rebuild)))
        if not rebuild and self._clustering_current():
            return self._still(lambda: action(run.clustering(ClusteringConfig())))
        job = self._still(lambda: self._begin_clustering(run))
        self._set("status", f"clustering {job.features.shape[0]} Gaussians of step {job.step} in the background "
                            f"(training goes on)...")  # fmt: skip
        job.compute()
        return self._still(lambda: action(self._install_clustering(run, job)))

    def _after_clustering(self, instances):
        """After Cluster instances: the query answered again (its old instance ids were of the old clustering)."""
        if split_queries(self._get("query")):
            self._answer_box()
        else:
            self._shown(instances)
        return instances

    def _shown(self, instances):
        self._show_clustering()
        return instances

    def _query_settings(self) -> tuple:
        """What an answer depends on: the Query and Negatives boxes, the sliders, and the clustering."""
        scales = None if self._get("auto_scale") else (float(self._get("scale")),)
        return (tuple(split_queries(self._get("query"))), tuple(split_queries(self._get("negatives"))),
                float(self._get("threshold")), float(self._get("min_score")), scales, self._clustered_at)  # fmt: skip

    def _answer_box(self) -> List[QueryResult]:
        """Answer what the boxes say now (not when the edit was queued: keys typed meanwhile count)."""
        settings = self._query_settings()
        texts, negatives, threshold, min_score, scales, _ = settings
        if not texts:
            self._forget_query()
            return []
        run = self._run
        assert run is not None
        selection = SelectionConfig(threshold=threshold, threshold_mode="relative", min_score=min_score)
        results = self._answer(run, list(texts), list(negatives), selection, list(scales) if scales else None)
        self._answered = settings
        return results

    def _clustering_current(self) -> bool:
        """Live: whether the clustering made earlier still serves (it follows densification; the answer reads it
        where the Gaussians hold still, without a round trip of its own)."""
        run = self._run
        return self.live and run is not None and self._clustered_step is not None and not self._predates_semantics(run)

    def _predates_semantics(self, run: TrainedRun) -> bool:
        """Whether the live clustering was made before the semantic losses started, and training is past it."""
        return self._clustered_step is not None and self._clustered_step < run.semantic_start_step <= run.step

    def _cluster_checkpoint(self, run: TrainedRun, rebuild: bool):
        instances = run.clustering(ClusteringConfig(), rebuild=rebuild)
        if rebuild or not self._clustered_at:
            self._clustered_at = self._step_label()
        return instances

    def _begin_clustering(self, run: TrainedRun):
        if not self._following:
            run.follow_densification(self._follow_values)
            self._following = True
        return run.begin_clustering(ClusteringConfig())

    def _install_clustering(self, run: TrainedRun, job):
        instances = run.finish_clustering(job)
        self._clustered_step, self._clustered_at = job.step, f"step {job.step}"
        self._clustered_time = time.monotonic()
        self._results, self._clicked, self._answered = [], -1, None  # their ids were of the old clustering
        self._show_selection = False
        self._set("matches", "")
        self._set("status", f"{instances.num_instances} instances (clustering of {self._clustered_at}"
                            f"{self._clustering_note(run)})")  # fmt: skip
        return instances

    def _show_clustering(self) -> None:
        run = self._run
        assert run is not None
        instances = run.clustering(ClusteringConfig())
        self._refresh(run)
        if not self._show_selection:
            self._set("status", f"{instances.num_instances} instances (clustering of {self._clustered_at}"
                                f"{self._clustering_note(run)}); output 'instances' shows them")  # fmt: skip

    def _clustering_note(self, run: TrainedRun) -> str:
        if not self.live:
            return ""
        if self._clustered_step is not None and self._clustered_step < run.semantic_start_step:
            return (f", made before the semantic losses start at step {run.semantic_start_step}: press Cluster "
                    f"instances (or edit the query) after it")  # fmt: skip
        return f", following the Gaussians: {run.num_gaussians} at step {run.step}"

    def _answer(self, run: TrainedRun, texts, negatives, selection, scales) -> List[QueryResult]:
        self._results = answer_queries(run, texts, negatives=negatives, selection=selection, scales=scales)
        self._history = list(dict.fromkeys(self._history + texts))
        self._show_selection = True
        self._refresh(run)
        self._set("status", self.describe())
        return self._results

    def _forget_query(self) -> None:
        self._results, self._answered = [], None
        self._show_selection = self._clicked >= 0
        if self._run is not None and self._values is not None:
            self._refresh(self._run)
        if self._clicked < 0:
            self._set("status", self._run_error or NO_QUERY)

    def _follow_values(self, lineage: Tensor) -> None:
        """The run's clusterings followed densification (`lineage` [N]: each Gaussian's ancestor): so do the
        answers' masks, heat maps and Gaussian lists and the per-Gaussian channels."""
        run = self._run
        assert run is not None
        labels = None
        for result in self._results:
            mask = result.selection.mask
            result.selection.mask = mask[lineage.to(mask.device)]
            if result.relevancy is not None:
                result.relevancy = result.relevancy[lineage.to(result.relevancy.device)]
            for instance in result.selection.instances:
                if labels is None:  # an answer exists, so does its (already followed) clustering
                    labels = run.clustering(ClusteringConfig()).labels
                members = torch.nonzero(labels == instance.id).reshape(-1)
                instance.gaussian_indices = members.to(instance.gaussian_indices.device)
        if self._values is not None:
            self._values = self._values[lineage.to(self._values.device)]

    def _still(self, action: Callable[[], Any]) -> Any:
        """Run `action` where the Gaussians hold still and return its result (or raise its error): here when this
        thread already is there (or there is no viewer); during training on the training thread between two
        iterations (`_on_training_iteration`); otherwise (training paused or done, `ns-viewer`) under the train
        lock. Never hold the panel's lock inside `action` and wait here for another thread."""
        if getattr(self._local, "still", False) or self._viewer is None:
            return action()
        lock = getattr(self._viewer, "train_lock", None)
        job = _Job(action)
        if self._training_running():
            with self._wake:
                self._still_jobs.append(job)
            while not job.done.wait(0.05):
                if self._training_running():
                    continue
                with self._wake:  # training paused or ended meanwhile: run it here unless its callback took it
                    claimed = job in self._still_jobs
                    if claimed:
                        self._still_jobs.remove(job)
                if claimed:
                    self._run_locked(job, lock)
        else:
            self._run_locked(job, lock)
        return job.outcome()

    def _run_locked(self, job: "_Job", lock) -> None:
        with lock if lock is not None else nullcontext():
            self._local.still = True
            try:
                job.run()
            finally:
                self._local.still = False

    def _training_running(self) -> bool:
        trainer = getattr(self._viewer, "trainer", None) if self._viewer is not None else None
        return trainer is not None and not self._training_ended and trainer.training_state == "training"

    def training_callbacks(self) -> List[TrainingCallback]:
        """The pipeline's training callbacks of the panel: after every iteration the clustering and the answer
        follow densification and the panel's queued reads of the model run (`_still`); after training the panel
        stops waiting for iterations."""
        return [TrainingCallback([TrainingCallbackLocation.AFTER_TRAIN_ITERATION], self._on_training_iteration),
                TrainingCallback([TrainingCallbackLocation.AFTER_TRAIN], self._on_training_end)]  # fmt: skip

    def _on_training_iteration(self, step: int) -> None:
        with self._wake:
            jobs, self._still_jobs = self._still_jobs, []
            refresh = self._refresh_due(step)
        if refresh:  # queued for the worker like a press of Cluster instances: clustered off the lock, answered again
            self._refresh_asked = step
            self._request("cluster", lambda: self.cluster(rebuild=True))
        self._local.still = True
        try:
            run = self._run
            if run is not None and run.follow_gaussians() and self._results:
                self._set("status", self.describe())
            for job in jobs:
                job.run()
        finally:
            self._local.still = False

    def _on_training_end(self, step: int) -> None:
        self._training_ended = True

    def _refresh_due(self, step: int) -> bool:
        """Whether an answered query's live clustering is old enough to be made again (the worker idle; under
        `_wake`)."""
        if self._clustered_step is None or not self._results or self._busy or self._requests:
            return False
        since = max(self._clustered_step, self._refresh_asked if self._refresh_asked is not None else -1)
        return (step - since >= self.live_refresh_steps
                and time.monotonic() - self._clustered_time >= self.live_refresh_seconds)  # fmt: skip

    def _take_callbacks(self) -> None:
        """Make every element's callback queue its action for the worker instead of running it in nerfstudio's
        wrapper, which holds the train lock (waiting for a training iteration, blocking frames) and which setting a
        value would re-enter (viser calls the callbacks of a value set in code too)."""
        for name, element in self._elements.items():
            action = self._actions[name]
            if self._elements[name].disabled:  # display-only (status, matches): nothing to run
                element.cb_hook = lambda element: None
                continue
            element.cb_hook = lambda element, name=name, action=action: self._request(name, lambda: action(element))

    def _request(self, name: str, action: Callable[[], Any]) -> None:
        """Queue `action` for the worker (replacing a queued one of the same element: the latest edit wins)."""
        with self._wake:
            self._requests.pop(name, None)
            self._requests[name] = action if name in SCHEDULES_ITSELF else (lambda: self._still(action))
            if self._worker is None:
                self._worker = threading.Thread(target=self._work, name="ilov3splat-panel", daemon=True)
                self._worker.start()
            self._wake.notify_all()

    def idle(self, timeout: Optional[float] = None) -> bool:
        """Wait until the worker has run every queued action; False if `timeout` seconds passed first."""
        with self._wake:
            return self._wake.wait_for(lambda: not self._requests and not self._busy, timeout)

    def _work(self) -> None:
        while True:
            with self._wake:
                self._wake.wait_for(lambda: bool(self._requests))
                name = next(iter(self._requests))
                action = self._requests.pop(name)
                self._busy = True
            try:
                action()
            except Exception as err:  # shown, not lost in a thread: the panel keeps working
                traceback.print_exc(file=sys.stderr)
                self._set("status", f"error: {err} (the traceback is in the terminal)")
            finally:
                with self._wake:
                    self._busy = False
                    self._wake.notify_all()
            if self._viewer is not None and hasattr(self._viewer, "_trigger_rerender"):
                self._viewer._trigger_rerender()

    def _scale_changed(self) -> None:
        if not self._get("auto_scale"):
            self.update_query()

    def clear(self) -> None:
        """Forget the query and the click: the viewer shows the RGB model's outputs again."""
        with self._lock:
            self._results, self._clicked, self._values, self._show_selection = [], -1, None, False
            self._answered = None
            self._last_view = None
            self._set("query", "")  # in the viewer this queues an empty query for the worker: nothing to answer
            self._set("matches", "")
            self._set("status", self._run_error or NO_QUERY)

    def describe(self) -> str:
        """The status line: per query, its instances (id, score, Gaussian count) or "no match"."""
        parts = []
        for result in self._results:
            found = ", ".join(f"#{i.id} {i.score:.3f} ({i.gaussian_indices.numel()} G)"
                              for i in result.selection.instances)  # fmt: skip
            count = len(result.selection.instances)
            parts.append(f"{result.text!r}: " + (f"{count} instance(s): {found}" if count else "no match"))
        note = self._clustering_note(self._run) if self._run is not None else ""
        return "; ".join(parts) + f" [clustering of {self._clustered_at}{note}]"

    def _refresh(self, run: TrainedRun) -> None:
        """Rebuild the per-Gaussian channels from the query results, the click and the clustering."""
        instances = run.clustering(ClusteringConfig())
        labels = instances.labels
        selected = torch.zeros(labels.shape[0], dtype=torch.bool)
        for result in self._results:
            selected |= result.selection.mask.cpu()
        if self._clicked >= 0:
            selected |= labels == self._clicked
        for result in self._results:
            if result.relevancy is None:  # answered on cluster representatives: decode all once for the heat map
                result.relevancy = gaussian_relevancy(run, result.text, result.scale)
        heat = normalised_relevancy([r.relevancy for r in self._results]) if self._results else None
        self._values = gaussian_values(heat, selected, instance_colors(labels), labels.shape[0], run.device)

    # ---------------------------------------------------------------------------------------------------------
    # Click to select

    def _arm_click(self) -> None:
        if self._viewer is None:
            return
        self.viewer_control.register_pointer_cb("click", self._on_click)
        self._set("matches", "click on the render to select the instance under the pointer")

    def _on_click(self, click: ViewerClick) -> None:
        self.viewer_control.unregister_pointer_cb()
        origin = torch.tensor(click.origin, dtype=torch.float32)
        direction = torch.tensor(click.direction, dtype=torch.float32)
        self._request("select", lambda: self.select_at(origin, direction))

    def select_at(self, origin: Tensor, direction: Tensor) -> int:
        """Select the instance hit by a ray (viewer click, in the training frame) and show its best text matches
        from the query history and the scene's categories. Returns the instance id, -1 for none."""
        with self._lock:
            picked = self._with_clustering(lambda _: self._select_along(origin, direction))
            return -1 if picked is None else picked

    def _select_along(self, origin: Tensor, direction: Tensor) -> int:
        run = self._run
        assert run is not None
        instances = run.clustering(ClusteringConfig())
        params = run.gaussian_parameters()
        self._clicked = instance_along_ray(run.means.cpu(), params["scales"], run.opacities.cpu(),
                                           instances.labels, origin, direction)  # fmt: skip
        self._show_selection = bool(self._results) or self._clicked >= 0
        self._refresh(run)
        if self._clicked < 0:
            self._set("matches", "no instance under the pointer")
            return -1
        count = int((instances.labels == self._clicked).sum())
        matches = self.text_matches(self._clicked)
        found = ", ".join(f"{text} {score:.3f}" for text, score in matches) or "no vocabulary yet: type a query"
        self._set("matches", f"#{self._clicked} ({count} G): {found}")
        return self._clicked

    def vocabulary(self) -> List[str]:
        """The texts a clicked instance is matched against: the query history, then the scene's categories."""
        words = list(self._history)
        if self._run is not None:
            from ilov3splat_ns.formats.ground_truth import load_ground_truth

            try:
                words += load_ground_truth(self._run.scene_dir, require_points=False).categories
            except (Ilov3SplatError, OSError):
                pass  # a scene without ground truth: the query history only
        return list(dict.fromkeys(words))

    @torch.no_grad()
    def text_matches(self, instance: int, texts: Optional[Sequence[str]] = None) -> List[tuple]:
        """(text, score) best first: mean LERF relevancy of the instance's Gaussians to each text, at the best
        scale of the sweep (the score a query for that text would give the instance)."""
        run = self._run
        texts = list(texts) if texts is not None else self.vocabulary()
        if run is None or not texts:
            return []
        labels = run.clustering(ClusteringConfig()).labels
        members = torch.nonzero(labels == instance).reshape(-1)
        if members.numel() == 0:
            return []
        members = members[representative_indices(torch.zeros(members.numel(), dtype=torch.long))]
        encoder = run.text_encoder()
        vocabulary = encoder.encode_text(texts).to(run.device)
        canonical = encoder.encode_text(list(CANONICAL_NEGATIVES)).to(run.device)
        codes = run.language_codes(members.to(run.device))
        scores = torch.stack([lerf_relevancy(run.decode_language(codes, float(s)), vocabulary, canonical).mean(-1)
                              for s in default_scales()]).amax(dim=0)  # fmt: skip
        order = torch.argsort(scores, descending=True)[:TOP_MATCHES].tolist()
        return [(texts[i], float(scores[i])) for i in order]

    # ---------------------------------------------------------------------------------------------------------
    # Rendering and export

    @torch.no_grad()
    def outputs_for_camera(self, camera, rgb: Tensor) -> Dict[str, Tensor]:
        """The panel's outputs for one camera: `relevancy` and `selection` while a query or click is set,
        `instances` once clustered; {} otherwise (the RGB model's outputs stay as they are)."""
        if self._run is None or self._values is None:
            return {}
        run = self._run
        run.follow_gaussians()  # the viewer renders holding the train lock: the Gaussians hold still
        values = self._values
        if values is None or values.shape[0] != run.num_gaussians:  # replaced, not densified (a checkpoint loaded)
            self._values = None
            self._set("status", f"the Gaussians changed since the clustering of {self._clustered_at}: press "
                                f"Cluster instances (or edit the query) to update")  # fmt: skip
            return {}
        rendered, _ = run.render(camera, values)
        outputs = compose_outputs(rgb, rendered)
        if not self._show_selection:
            return {"instances": outputs["instances"]}
        self._last_view = {"camera": camera, "selected": selected_pixels(rendered).cpu().numpy()}
        return outputs

    def export(self) -> Optional[Path]:
        """Write the selection where `ilov3splat-query` writes: RUN/queries/<query>.ply per matched query and
        summary.json, plus the selected pixels of the last viewer frame (viewer_view.png, its camera in the
        summary). Returns the summary's path (None when nothing is selected)."""
        from ilov3splat_ns.query.scene_query import write_selection_ply

        with self._lock:
            run = self._run
            if run is None or not self._show_selection:
                self._set("exported", "nothing selected: type a query or click an instance first")
                return None
            out = (run.config_path.parent if run.config_path is not None else Path("outputs")) / "queries"
            summary: Dict = {"source": "ilov3splat viewer", "config": str(run.config_path),
                             "checkpoint": str(run.checkpoint), "clustering": self._clustered_at,
                             "text_encoder": run.semantics.text_encoder.describe(),
                             "num_gaussians": run.num_gaussians, "queries": []}  # fmt: skip
            selections = [(result.text, result.selection.mask, result.summary()) for result in self._results]
            if self._clicked >= 0:
                mask = run.clustering(ClusteringConfig()).labels == self._clicked
                selections.append(
                    (
                        f"instance {self._clicked}",
                        mask,
                        {"query": f"instance {self._clicked}", "instances": [{"id": self._clicked}]},
                    )
                )
            for text, mask, entry in selections:
                if bool(mask.any()):
                    entry["ply"] = str(out / f"{file_slug(text)}.ply")
                    write_selection_ply(run, out / f"{file_slug(text)}.ply", mask)
                summary["queries"].append(entry)
            if self._last_view is not None:
                camera = self._last_view["camera"]
                write_mask_png(out / "viewer_view.png", self._last_view["selected"])
                summary["view"] = {
                    "mask": str(out / "viewer_view.png"),
                    "camera_to_world": camera.camera_to_worlds[0].cpu().tolist(),
                    "fx": float(camera.fx[0]), "fy": float(camera.fy[0]), "cx": float(camera.cx[0]),
                    "cy": float(camera.cy[0]), "width": int(camera.width[0]), "height": int(camera.height[0]),
                }  # fmt: skip
            write_json(out / "summary.json", summary)
            self._set("exported", str(out / "summary.json"))
            return out / "summary.json"

    # ---------------------------------------------------------------------------------------------------------
    # Editing: Hide selection / Show only selection (the RGB render without, or with only, the selected instances)
    # and Save edited scene (what ilov3splat-edit writes). Reached through `camera_outputs`, the model's hook.

    EDIT_VIEWS = ("all", "hide", "only")
    """What the RGB render shows: everything, the scene without the selection, or the selection only."""

    def _init_editing(self) -> None:
        self._edit_view = "all"
        elements: Dict[str, ViewerElement] = {
            "hide_selection": ViewerCheckbox("Hide selection", False, cb_hook=lambda e: self._toggled("hide", e.value),
                                             hint="Render the scene without the selected instances (what Save "
                                                  "edited scene and ilov3splat-edit --remove save)"),
            "show_only_selection": ViewerCheckbox("Show only selection", False,
                                                  cb_hook=lambda e: self._toggled("only", e.value),
                                                  hint="Render only the selected instances (ilov3splat-edit --keep)"),
            "save_edit": ViewerButton("Save edited scene", cb_hook=lambda _: self.save_edited_scene()),
            "edited": ViewerText("Edited scene", "", disabled=True,
                                 hint="Where Save edited scene wrote (a 3DGS PLY and a run for ns-viewer)"),
        }  # fmt: skip
        for index, (name, element) in enumerate(elements.items()):
            setattr(self, f"element_{50 + index:02d}_{name}", element)  # after the query elements
        self._elements.update(elements)
        self._actions.update({name: element.cb_hook for name, element in elements.items()})  # the worker runs them

    def _toggled(self, view: str, on: bool) -> None:
        if on:
            self.set_edit_view(view)
        elif self._edit_view == view:
            self.set_edit_view("all")

    def set_edit_view(self, view: str) -> None:
        """Show everything ("all"), the scene without the selection ("hide") or the selection only ("only")."""
        if view not in self.EDIT_VIEWS:
            raise ValueError(f"edit view {view!r}: one of {self.EDIT_VIEWS}")
        with self._lock:
            self._edit_view = view  # first: unticking the other box calls _toggled, which then leaves it be
            self._set("hide_selection", view == "hide")
            self._set("show_only_selection", view == "only")
        if self._viewer is not None and hasattr(self._viewer, "_trigger_rerender"):
            self._viewer._trigger_rerender()

    def selected_gaussians(self) -> Optional[Tensor]:
        """bool [N]: the Gaussians of the selected instances (queries and click); None when nothing is selected."""
        run = self._run
        if run is None or not self._show_selection:
            return None
        selected = torch.zeros(run.num_gaussians, dtype=torch.bool)
        for result in self._results:
            if result.selection.mask.shape[0] != selected.shape[0]:
                return None  # densified since the query (training)
            selected |= result.selection.mask.cpu()
        if self._clicked >= 0:
            labels = run.clustering(ClusteringConfig()).labels
            if labels.shape[0] == selected.shape[0]:
                selected |= labels.cpu() == self._clicked
        return selected if bool(selected.any()) else None

    @torch.no_grad()
    def edited_view(self, camera) -> Dict[str, Tensor]:
        """The render (rgb, accumulation, depth) without / with only the selection while Hide / Show only selection
        is on; {} otherwise."""
        if self._edit_view == "all":
            return {}
        selected = self.selected_gaussians()
        if selected is None:
            return {}
        assert self._run is not None
        return self._run.render_rgb(camera, selected if self._edit_view == "only" else ~selected)

    def camera_outputs(self, camera, rgb: Tensor) -> Dict[str, Tensor]:
        """The model's `camera_output_hook`: the edited render (Hide / Show only selection) replacing the RGB model's
        outputs, and the query outputs (`outputs_for_camera`) composed over it."""
        edited = self.edited_view(camera)
        return {**self.outputs_for_camera(camera, edited.get("rgb", rgb)), **edited}

    def save_edited_scene(self) -> Optional[Path]:
        """Write the scene without the selection (with only it while Show only selection is on) as ilov3splat-edit
        does, into RUN/edits/<remove|keep>_<queries>[_2, ...]. Returns the folder (None when nothing was written)."""
        with self._lock:
            run, selected = self._run, self.selected_gaussians()
            if run is None or selected is None:
                self._set("edited", "nothing selected: type a query or click an instance first")
                return None
            keep_selected = self._edit_view == "only"
            texts = [result.text for result in self._results]
            if self._clicked >= 0:
                texts.append(f"instance {self._clicked}")
            request = {"viewer": {"queries": [result.text for result in self._results],
                                  "negatives": split_queries(self._get("negatives")),
                                  "clicked_instance": self._clicked if self._clicked >= 0 else None,
                                  "mode": "keep" if keep_selected else "remove", "clustering_of": self._clustered_at},
                       "selection": {"threshold": float(self._get("threshold")), "threshold_mode": "relative",
                                     "min_score": float(self._get("min_score")), "score_level": "instance"}}  # fmt: skip
            verb = "keep" if keep_selected else "remove"
            run_dir = run.config_path.parent if run.config_path is not None else Path("outputs")
            base = run_dir / "edits" / (f"{verb}_" + "_".join(file_slug(t) for t in texts))[:80]
            folder, count = base, 1
            while folder.exists():
                count += 1
                folder = base.with_name(f"{base.name}_{count}")
            try:
                plan = plan_from_selection(run, selected, keep_selected, ClusteringConfig(), request=request)
                scene = write_edited_scene(run, plan, folder, command="ilov3splat viewer (Save edited scene)")
            except (EditError, OSError) as err:
                self._set("edited", f"not saved: {err}")
                return None
            self._set("edited", f"{scene.config} ({scene.num_gaussians} Gaussians; {scene.ply.name} beside)")
            return scene.folder


class _Job:
    """An action to run where the Gaussians hold still (`QueryPanel._still`), and its outcome."""

    def __init__(self, action: Callable[[], Any]) -> None:
        self.action = action
        self.done = threading.Event()
        self.value: Any = None
        self.error: Optional[BaseException] = None

    def run(self) -> None:
        try:
            self.value = self.action()
        except BaseException as err:  # raised again on the thread that waits for it
            self.error = err
        finally:
            self.done.set()

    def outcome(self) -> Any:
        if self.error is not None:
            raise self.error
        return self.value
