#!/usr/bin/env bash
# One GPU session's measurements (docs/performance.md): run on the device machine from the repo root with .gpu/
# carried (../shared/gpu copied there, plus data/lego-400 and data/gsplat_test_garden.npz). Logs go to $OUT.
#   ITERS (default 5000): iterations of the splatfacto / ilov3splat RGB comparison
#   JOINT_ITERS (default 1000): iterations of the joint model on lego with a random cache of realistic size
#   QUICK=1: garden + the RGB comparison only (no CUDA tests, no joint model)
#   PART=1: hash grid, garden and the RGB comparison; PART=2: joint model, clustering, preprocessing, CUDA tests
#     (default both; two calls keep each under the device tool's 10-minute limit when iterations are high)
#   MINIMAL=1: CUDA tests of the Triton hash grid and the visible-only language field, hash grid speed
#     (torch reference / Triton at 300k and 1M points), one joint step's time and peak memory at the authors'
#     capacity, garden, then splatfacto / ilov3splat RGB / ilov3splat joint at ITERS in one lego run
#     (for a short device budget)
#   SPEED=1: the joint step's speed: CUDA tests (lattice render, compiled losses, device targets), the
#     semantic part of a step eager vs compiled, one joint step at the authors' capacity, splatfacto vs the joint
#     model before / now on lego at ITERS and at full resolution (FULL_ITERS), then clustering and query at
#     100k / 1M / 3M Gaussians (CLUSTER_SIZES; each size bounded by CLUSTER_TIMEOUT, default 100 s);
#     SPEED_PARTS="tests step lego full cluster" picks parts (all of them take two device calls)
#   JOINT_TIMEOUT (default 420): seconds before the joint run is stopped; its logs and events still come back
#   LIFT=1: ilov3splat-lift on a real splatfacto run: ns-train splatfacto on lego-400 (LIFT_ITERS, default 3000),
#     a random cache of realistic size, then the lift (time, peak memory, lift.json), a query and ns-eval of the
#     lifted run (docs/lifting.md; one device call)
set -uo pipefail
. .gpu/prelude.sh || exit 1
# Extra wheels for the preprocessing/clustering parts (benchmarks/gpu_wheels.sh), when carried as .whl/.
[ -d .whl ] && python3 -m pip install -q --no-index --no-deps --no-compile --upgrade --target /tmp/site .whl/*.whl
export PYTHONPATH=$PWD:$PYTHONPATH PYTHONUNBUFFERED=1
export NERFSTUDIO_METHOD_CONFIGS="ilov3splat=ilov3splat_ns.ilov3splat_config:ilov3splat_method"
OUT=${OUT:-/tmp/gpu_out}; mkdir -p "$OUT"
ITERS=${ITERS:-5000}; JOINT_ITERS=${JOINT_ITERS:-1000}
nvidia-smi --query-gpu=name,memory.total --format=csv > "$OUT/gpu.txt" 2>&1
cat "$OUT/gpu.txt"
PART=${PART:-all}
lego=/tmp/lego-400; rm -rf $lego; cp -r .gpu/data/lego-400 $lego
# Most decisive measurements first; every step writes its log under $OUT, so a stopped call still reports.

clustering_sizes() {  # clustering and query time at 100k, 1M, 3M Gaussians, one process per size (bounded)
    for n in ${CLUSTER_SIZES:-100000 1000000 3000000}; do
        timeout ${CLUSTER_TIMEOUT:-100} python benchmarks/clustering_speed.py --device cuda --jobs 16 --sweep \
            --fixture .gpu/data/gsplat_test_garden.npz --sizes $n --traceback-after $((${CLUSTER_TIMEOUT:-100} - 5)) \
            >> "$OUT/clustering.log" 2>&1 \
            || echo "N=$n: stopped or failed (rc $?)" >> "$OUT/clustering.log"
    done
    grep -E "^N=|stopped" "$OUT/clustering.log"
}

hash_grid_speed() {  # hash_grid_speed "POINTS...": torch reference vs Triton, forward + backward (HASH_POINTS wins)
    timeout 150 python benchmarks/hash_grid_speed.py --device cuda --repeats 3 --points ${HASH_POINTS:-$1} \
        > "$OUT/hash_grid.log" 2>&1; sed -n '/^fwd+bwd/,$p' "$OUT/hash_grid.log"
}

lego_compare() {  # lego_compare TAG ITERATIONS COMMON_ARGS: splatfacto, the joint model before the lattice render
    # and the compiled losses ("before": stride 1, compile off) and the joint model's defaults, in one run each
    local tag=$1 iters=$2 common=$3 joint="--pipeline.model.semantic-start-step 0 --pipeline.model.instance-ramp-steps 0"
    local before="$joint --pipeline.model.semantic-render-stride 1 --pipeline.model.semantic-compile off"
    # (LEGO_METHODS / FULL_METHODS may add ilov3splat:graphs, the semantic losses as CUDA graphs, and
    # ilov3splat:allvis, the language field at every Gaussian: no visible-set sync)
    local methods=${4:-"splatfacto ilov3splat:before ilov3splat:joint"}
    mkdir -p /tmp/speed
    [ -d $lego/ilov3splat_cache ] || python benchmarks/random_cache.py --data $lego > /tmp/speed/random_cache.log 2>&1
    timeout "${5:-${JOINT_TIMEOUT:-420}}" python benchmarks/lego_vs_splatfacto.py --data $lego --iterations "$iters" \
        --methods $methods --output-dir /tmp/bench_$tag \
        --extra-args splatfacto="$common" ilov3splat:before="$common $before" ilov3splat:joint="$common $joint" \
        ilov3splat:graphs="$common $joint --pipeline.model.semantic-compile reduce-overhead" \
        ilov3splat:allvis="$common $joint --pipeline.model.visible-only-language False" \
        --out /tmp/speed/$tag/lego.json > "$OUT/$tag.log" 2>&1; tail -6 "$OUT/$tag.log"
    cp /tmp/speed/$tag/lego.json "$OUT/$tag.json" 2>/dev/null
    # the per-method train logs' tails (compile warnings, errors) go into the same log: at most 8 files come back
    for f in /tmp/speed/$tag/train_*.log; do
        echo "--- $f" >> "$OUT/$tag.log"; grep -ih "compile\|warn" "$f" | head -8 >> "$OUT/$tag.log"
        tail -12 "$f" >> "$OUT/$tag.log"
    done
}

if [ -n "${LIFT:-}" ]; then
    echo "== lift: splatfacto on lego-400 (${LIFT_ITERS:-3000} it), then ilov3splat-lift (random cache of realistic size)"
    python benchmarks/random_cache.py --data $lego > "$OUT/random_cache.log" 2>&1; tail -1 "$OUT/random_cache.log"
    start=$(date +%s)
    timeout ${LIFT_TRAIN_TIMEOUT:-360} python -m nerfstudio.scripts.train splatfacto --vis tensorboard \
        --viewer.quit-on-train-completion True --max-num-iterations ${LIFT_ITERS:-3000} --output-dir /tmp/lift_runs \
        --experiment-name lego --timestamp sf blender-data --data $lego > "$OUT/lift_train.log" 2>&1
    echo "splatfacto training: $(( $(date +%s) - start )) s (rc $?)"; tail -2 "$OUT/lift_train.log"
    lifted=/tmp/lift_out/lego/ilov3splat/lifted/config.yml
    /usr/bin/time -v timeout ${LIFT_TIMEOUT:-200} python -c "from ilov3splat_ns.lift.cli import entrypoint; entrypoint()" \
        --load-config /tmp/lift_runs/lego/splatfacto/sf/config.yml --output-dir /tmp/lift_out > "$OUT/lift.log" 2>&1
    grep -E "^lifted|Elapsed|Maximum resident|error" "$OUT/lift.log"
    cp /tmp/lift_out/lego/ilov3splat/lifted/lift.json "$OUT/" 2>/dev/null && grep -A6 timings "$OUT/lift.json"
    timeout 120 python -m ilov3splat_ns.query_cli --load-config $lifted --output-dir /tmp/lift_query --masks none \
        "excavator bucket" > "$OUT/lift_query.log" 2>&1; tail -2 "$OUT/lift_query.log"
    timeout 150 python -m nerfstudio.scripts.eval --load-config $lifted --output-path "$OUT/lift_ns_eval.json" \
        > "$OUT/lift_ns_eval.log" 2>&1; grep -o '"psnr": [0-9.]*' "$OUT/lift_ns_eval.json"
    exit 0
fi

if [ -n "${SPEED:-}" ]; then
    # SPEED_PARTS picks parts and their order (default all, ~15 min: two calls of the device tool):
    #   tests  CUDA tests of the lattice render, the compiled losses, the visible-only field, device targets
    #   step   the semantic part of a step (eager vs compiled) and one joint step at the authors' capacity
    #   lego   lego-400 at ITERS (default resolution schedule: 1/4 resolution for the first 3000 steps)
    #   full   lego-400 at full resolution (--pipeline.model.num-downscales 0), FULL_ITERS (default 1000)
    #   cluster  clustering and query at CLUSTER_SIZES
    #   profile  host ms per Python function of a training run (cProfile), splatfacto and the joint model,
    #            PROFILE_ITERS (default 1000), PROFILE_ARGS extra ns-train flags for both
    #   preprocess  preprocessing stages per 1000x750 view (random weights; .whl carried)
    #   triton   the Triton hash grid's CUDA tests (a failed compile's whole traceback in the log), then its speed
    #            against the torch reference at 300k and 1M points
    #   trace    torch.profiler over TRACE_STEPS (20) iterations of splatfacto and the joint model on lego at full
    #            resolution (benchmarks/train_step_trace.py): host ms per op, GPU busy/idle, syncs, one step's peak
    #            memory and the memory per optimiser group; TRACE_ARGS extra ns-train flags for both
    python -c "import torch, triton; print('torch', torch.__version__, 'triton', triton.__version__)"
    for part in ${SPEED_PARTS:-tests step lego full cluster}; do case $part in
    triton)
        echo "== CUDA tests: Triton hash grid"
        timeout ${TRITON_TIMEOUT:-150} python -m pytest -q -m gpu tests/test_hash_grid_triton.py -p no:cacheprovider \
            > "$OUT/pytest_gpu_triton.log" 2>&1; tail -3 "$OUT/pytest_gpu_triton.log"
        hash_grid_speed "300000 1000000" ;;
    tests)
        echo "== CUDA tests: lattice render, compiled losses, visible-only field, device-side targets"
        timeout ${TESTS_TIMEOUT:-180} python -m pytest -q -m gpu tests/test_lattice_render.py \
            tests/test_semantic_compile.py tests/test_visible_language.py tests/test_view_tensors.py \
            tests/test_clustering.py tests/test_optimizers.py tests/test_losses_sync_free.py -p no:cacheprovider > "$OUT/pytest_gpu_speed.log" 2>&1; tail -3 "$OUT/pytest_gpu_speed.log" ;;
    step)
        if [ "${STEP_HOST:-1}" != 0 ]; then
            echo "== semantic part of a joint step: memory-mapped reads, device sampling, compiled"
            timeout ${STEP_TIMEOUT:-150} python benchmarks/semantic_step_host.py --device cuda > "$OUT/step.log" 2>&1
            tail -4 "$OUT/step.log"
        fi
        echo "== one joint step at the authors' capacity (300k Gaussians, 1000x750): fused, lattice, compiled"
        echo "== joint step" >> "$OUT/step.log"
        timeout ${JOINT_STEP_TIMEOUT:-120} python benchmarks/joint_step_memory.py --gaussians 300000 --profile \
            >> "$OUT/step.log" 2>&1; grep -A7 "^| 300000" "$OUT/step.log" ;;
    lego)
        echo "== lego, $ITERS iterations: splatfacto vs ilov3splat joint, before and now (random cache of realistic size)"
        lego_compare lego "$ITERS" "" "${LEGO_METHODS:-}" ;;
    full)
        echo "== lego at full resolution, ${FULL_ITERS:-1000} iterations"
        lego_compare full "${FULL_ITERS:-1000}" "--pipeline.model.num-downscales 0" "${FULL_METHODS:-}" \
            "${FULL_TIMEOUT:-${JOINT_TIMEOUT:-420}}" ;;
    cluster)
        echo "== clustering and query"
        clustering_sizes ;;
    profile)
        echo "== host time per function in training (cProfile), splatfacto vs the joint model, ${PROFILE_ITERS:-1000} it"
        mkdir -p /tmp/speed/profile
        [ -d $lego/ilov3splat_cache ] || python benchmarks/random_cache.py --data $lego > /tmp/speed/random_cache.log 2>&1
        joint="--pipeline.model.semantic-start-step 0 --pipeline.model.instance-ramp-steps 0"
        timeout ${PROFILE_TIMEOUT:-300} python benchmarks/lego_vs_splatfacto.py --data $lego --profile \
            --iterations ${PROFILE_ITERS:-1000} --methods splatfacto ilov3splat:joint --output-dir /tmp/bench_profile \
            --extra-args splatfacto="${PROFILE_ARGS:-}" ilov3splat:joint="${PROFILE_ARGS:-} $joint" \
            --out /tmp/speed/profile/profile.json > "$OUT/profile.log" 2>&1; tail -3 "$OUT/profile.log"
        cp /tmp/speed/profile/profile_*.txt "$OUT/" 2>/dev/null
        for f in /tmp/speed/profile/train_*.log; do echo "--- $f" >> "$OUT/profile.log"; tail -8 "$f" >> "$OUT/profile.log"; done ;;
    trace)
        echo "== torch.profiler over ${TRACE_STEPS:-20} iterations at full resolution (TRACE_ARGS), splatfacto vs the joint model"
        mkdir -p /tmp/speed
        [ -d $lego/ilov3splat_cache ] || python benchmarks/random_cache.py --data $lego > /tmp/speed/random_cache.log 2>&1
        joint="--pipeline.model.semantic-start-step 0 --pipeline.model.instance-ramp-steps 0"
        for m in ${TRACE_METHODS:-splatfacto ilov3splat}; do
            extra="--pipeline.model.num-downscales 0 ${TRACE_ARGS:-}"; [ "$m" = ilov3splat ] && extra="$extra $joint"
            timeout ${TRACE_TIMEOUT:-150} python benchmarks/train_step_trace.py --method $m --data $lego \
                --steps ${TRACE_STEPS:-20} --out "$OUT/trace_$m.txt" -- $extra > /tmp/speed/trace_$m.log 2>&1 \
                || { echo "trace $m: stopped or failed (rc $?)"; tail -20 /tmp/speed/trace_$m.log >> "$OUT/trace_$m.txt"; }
            grep -E "^wall|^GPU over|^memory|^CUDA runtime" "$OUT/trace_$m.txt"
        done ;;
    preprocess)  # needs open_clip_torch and segment-anything carried as .whl (benchmarks/gpu_wheels.sh)
        echo "== preprocessing stages per 1000x750 image (random weights)"
        timeout ${PREPROCESS_TIMEOUT:-100} python benchmarks/preprocess_speed.py --device cuda \
            --repeats ${PREPROCESS_REPEATS:-3} --json "$OUT/preprocess.json" > "$OUT/preprocess.log" 2>&1
        tail -8 "$OUT/preprocess.log" ;;
    *) echo "unknown SPEED_PARTS entry: $part" ;;
    esac; done
    exit 0
fi

if [ -n "${MINIMAL:-}" ]; then
    echo "== CUDA tests: Triton hash grid, visible-only language field"
    timeout 180 python -m pytest -q -m gpu tests/test_hash_grid_triton.py tests/test_visible_language.py \
        -p no:cacheprovider > "$OUT/pytest_gpu_triton.log" 2>&1; tail -3 "$OUT/pytest_gpu_triton.log"
    echo "== hash grid"
    hash_grid_speed "300000 1000000"
    echo "== one joint step at the authors' capacity (300k Gaussians, 1000x750)"
    timeout 150 python benchmarks/joint_step_memory.py --gaussians 300000 > "$OUT/joint_step.log" 2>&1
    tail -9 "$OUT/joint_step.log"
    echo "== garden: reference vs gsplat"
    python benchmarks/reference_vs_gsplat_garden.py --fixture .gpu/data/gsplat_test_garden.npz --out "$OUT/garden.json" \
        > "$OUT/garden.log" 2>&1; tail -12 "$OUT/garden.log"
    echo "== lego: splatfacto, ilov3splat RGB-only, ilov3splat joint (random cache of realistic size)"
    python benchmarks/random_cache.py --data $lego > "$OUT/random_cache.log" 2>&1; tail -1 "$OUT/random_cache.log"
    python benchmarks/lego_vs_splatfacto.py --data $lego --iterations "$ITERS" \
        --methods splatfacto ilov3splat:rgb ilov3splat:joint --output-dir /tmp/bench_min \
        --extra-args ilov3splat:rgb="--pipeline.model.semantics False --pipeline.datamanager.require-semantics False" \
        ilov3splat:joint="--pipeline.model.semantic-start-step 0 --pipeline.model.instance-ramp-steps 0" \
        --out "$OUT/lego_min.json" > "$OUT/lego_min.log" 2>&1; tail -7 "$OUT/lego_min.log"
    echo "== clustering and query"
    clustering_sizes
    exit 0
fi

if [ "$PART" != 2 ]; then
    echo "== hash grid: torch reference vs Triton"
    hash_grid_speed "100000 300000 1000000"
    echo "== one joint step at the authors' capacity (300k Gaussians, 1000x750)"
    timeout 150 python benchmarks/joint_step_memory.py --gaussians 300000 > "$OUT/joint_step.log" 2>&1
    tail -9 "$OUT/joint_step.log"

    echo "== garden: reference vs gsplat"
    python benchmarks/reference_vs_gsplat_garden.py --fixture .gpu/data/gsplat_test_garden.npz --out "$OUT/garden.json" \
        > "$OUT/garden.log" 2>&1; tail -12 "$OUT/garden.log"

    echo "== lego: splatfacto vs ilov3splat (RGB)"
    python benchmarks/lego_vs_splatfacto.py --data $lego --iterations "$ITERS" --methods splatfacto ilov3splat \
        --extra-args ilov3splat="--pipeline.model.semantics False --pipeline.datamanager.require-semantics False" \
        --out "$OUT/lego_rgb.json" > "$OUT/lego_rgb.log" 2>&1; tail -6 "$OUT/lego_rgb.log"
    [ -n "${QUICK:-}" ] && exit 0
fi
[ "$PART" = 1 ] && exit 0

echo "== lego: joint model with a random cache of realistic size"
python benchmarks/random_cache.py --data $lego > "$OUT/random_cache.log" 2>&1; tail -1 "$OUT/random_cache.log"
timeout "${JOINT_TIMEOUT:-420}" python benchmarks/lego_vs_splatfacto.py --data $lego --iterations "$JOINT_ITERS" \
    --methods splatfacto ilov3splat \
    --extra-args ilov3splat="--pipeline.model.semantic-start-step 0 --pipeline.model.instance-ramp-steps 0" \
    --output-dir /tmp/bench_joint --out "$OUT/lego_joint.json" > "$OUT/lego_joint.log" 2>&1; tail -6 "$OUT/lego_joint.log"
# The event files carry per-step timings and memory even when the run was stopped early.
for d in /tmp/bench_joint/bench/*/*; do
    mkdir -p "$OUT/joint_events/$(basename "$d")"; cp "$d"/events.* "$OUT/joint_events/$(basename "$d")/" 2>/dev/null
done

echo "== clustering and query time vs number of Gaussians"
clustering_sizes

# Preprocessing needs open_clip_torch and segment-anything, which the GPU machine lacks: run
# benchmarks/gpu_wheels.sh here first and carry .whl (and .gpu) with the command.
if python -c "import open_clip, segment_anything" 2>/dev/null; then
    echo "== preprocessing stages per 1000x750 image (random weights)"
    timeout ${PREPROCESS_TIMEOUT:-100} python benchmarks/preprocess_speed.py --device cuda --repeats ${PREPROCESS_REPEATS:-3} --json "$OUT/preprocess.json" \
        > "$OUT/preprocess.log" 2>&1; tail -8 "$OUT/preprocess.log"
fi

echo "== tests on CUDA"
timeout "${TESTS_TIMEOUT:-150}" python -m pytest -q -m gpu tests/ -p no:cacheprovider > "$OUT/pytest_gpu.log" 2>&1
tail -3 "$OUT/pytest_gpu.log"
