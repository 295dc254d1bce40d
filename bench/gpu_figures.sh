#!/usr/bin/env bash
# The GPU figures still to be recorded in bench/RESULTS.md (issues 5, 6, 8, 9), one command each,
# in the order of their cost. Run on the GPU machine from the repo root; each step has its own time
# limit so a slow one cannot take the others' time. Output: bench/gpu_figures_<date>/<step>.txt.
# The machine lacks some packages: `bash bench/gpu_wheels.sh` here first, carry .whl, install it there (its header).
#   bash bench/gpu_figures.sh [step ...]     # steps: fps eval train msgeo agreement (default), medium econ refs table3
#                                            #        rescore
# (medium / econ / refs: the issue 8 training run and its baseline / oracle; table3: issue 9's ablation; several calls of at most $LIMIT s each;
#  each resumes)
set -uo pipefail
cd "$(dirname "$0")/.."
export XLA_PYTHON_CLIENT_PREALLOCATE=false
export JAXGRASP_CACHE="${JAXGRASP_CACHE:-/tmp/jaxgrasp_cache}"
# JAX's persistent compilation cache for the training steps (medium's PREWARM, table3): a step resumed in a later
# call, or compiled ahead by PREWARM, loads its program (session 17: +MS's first step 154 s compiling, 19 s loaded).
# Not set for the benchmark steps, which time compiles (a cached one would time a load); a caller's setting stands.
train_cache() { export JAX_COMPILATION_CACHE_DIR="${JAX_COMPILATION_CACHE_DIR:-$JAXGRASP_CACHE/xla}"; }
OUT="${OUT:-bench/gpu_figures_$(date +%F)}"
mkdir -p "$OUT"
ROOT="$JAXGRASP_CACHE/tiny"
complete() { grep -qs '"complete": true' "$1/synth_summary.json"; }  # a set root the synth calls complete
S="${SET:-medium}"  # the set of the medium / table3 / PREWARM steps
# T3_ARGS: the config overrides of Table III row $1 ("<row>" or "<row>+<seed>") on set $S, for its training
# (table3) and for its compile ahead of the data (medium's PREWARM); the config is configs/msgeograsp.py:<row>-gpu
t3_args() {
    local cfg=${1%%+*} seed=""; [ "$cfg" != "$1" ] && seed=${1#*+}
    T3_ARGS=("data.synth_variant=$S")
    [ -n "${EPOCHS:-}" ] && T3_ARGS+=("train.epochs=$EPOCHS")
    { [ "$cfg" = msgeo ] || [ "$cfg" = msft ]; } && T3_ARGS+=("train.init_from=$JAXGRASP_CACHE/runs/t3-$S-${EPOCHS:-paper}-ms")
    [ -n "$seed" ] && T3_ARGS+=("seed=$seed")
    [ -n "${EVAL_STRIDE:-}" ] && T3_ARGS+=("eval.ann_stride=$EVAL_STRIDE")
    [ "${DETECT:-0}" = 1 ] && T3_ARGS+=("eval.enabled=False")
    # baseline / oracle: once, with the base row
    { [ "$1" != base ] || [ "${REFS:-1}" = 0 ]; } && T3_ARGS+=("eval.references=()")  # (base+n: none)
    return 0
}
steps=("$@")
[ ${#steps[@]} -eq 0 ] && steps=(fps eval train msgeo agreement)
if [[ " ${steps[*]} " =~ \ (eval|train|msgeo)\  ]] && [ ! -f "$ROOT/synth_summary.json" ]; then
    # the tiny set these steps read (~70 s on the 16-core GPU machine)
    timeout 300 python -m jaxgrasp.synth --config configs/synth.py:tiny --out "$ROOT" --workers "$(nproc)" \
        > "$OUT/synth.txt" 2>&1 || echo "synth failed (see $OUT/synth.txt)"
fi
for s in "${steps[@]}"; do
    case "$s" in
        fps)  # issue 3: FPS on the GPU (target < 2.5 ms), the Pallas variants (SWEEP=1: the parameter sweep too,
            # whose exactness checks alone took > 330 s on an H200); rows print as measured
            JAXGRASP_FPS_SWEEP="${SWEEP:-}" timeout "${LIMIT_FPS:-${LIMIT:-300}}" python bench/kernels.py --repeats 10 --only sampling ;;
        eval)  # issue 6: evaluation frames/s (target: a 90 x 256 split in < 5 min = 77 frames/s)
            timeout "${LIMIT_EVAL:-400}" python bench/bench_eval.py --root "$ROOT" --make-dump baseline --score both \
                --ray-methods loop,dense ;;
        train)  # issue 8: samples/s (> 50), latency per frame (< 30 ms), parameters
            timeout "${LIMIT_TRAIN:-500}" python bench/bench_train.py --root "$ROOT" --workers 8 ;;
        msgeo)  # issue 9: latency of base vs MSGeoGrasp on the same card (paper: +2.3% to +6.0%)
            timeout "${LIMIT_MSGEO:-500}" python bench/bench_train.py --root "$ROOT" --backbones minkunet \
                --compare configs/msgeograsp.py:msgeo ;;
        medium)  # issues 8, 9: the GPU training set (configs/synth.py:${SET:-medium}; SET=medium_clean: clean
            # depth) into the cache (resumable)
            # + the test scenes' fingerprints (bench/scene_fingerprint.py): compare them with those of the test scenes
            # regenerated where the dumps are scored (poses must be equal there)
            # PREWARM="ms msgeo": meanwhile, one after another, those Table III rows' training steps compiled into the
            # persistent cache (`jaxgrasp.train --compile-only`, same overrides as table3's, so set EPOCHS / DETECT /
            # REFS as there; the frame count predicted from the set's config), so their runs skip the compile
            # (75-155 s a row); $OUT/prewarm-<row>.txt. The step waits for them (within LIMIT) before it ends.
            end=$((SECONDS + ${LIMIT:-560})) pw=""; train_cache
            if [ -n "${PREWARM:-}" ]; then
                ( for row in $PREWARM; do t3_args "$row"; left=$((end - SECONDS)); [ "$left" -ge 30 ] || break
                    timeout -k 10 "$left" python -m jaxgrasp.train --compile-only \
                        --config "configs/msgeograsp.py:${row%%+*}-gpu" "${T3_ARGS[@]}" > "$OUT/prewarm-$row.txt" 2>&1
                    echo "prewarm $row: rc $?"; done ) & pw=$!
            fi
            # SYNTH_ARGS: synth overrides, e.g. "scenes.test_seen=0 scenes.test_similar=0 scenes.test_novel=0":
            # the training scenes alone (the same ones: a scene's objects, poses and views are seeded by its id;
            # the test scenes' ~100 s saved where the rows are detected elsewhere, from SHIP's models); then
            # FP_SCENES=0-99 fingerprints those (default: the test scenes, 100-189).
            # shellcheck disable=SC2086
            timeout "${LIMIT:-560}" python -m jaxgrasp.synth --config "configs/synth.py:$S" \
                --out "$JAXGRASP_CACHE/$S" --quiet ${SYNTH_ARGS:-} \
            && python bench/scene_fingerprint.py "$JAXGRASP_CACHE/$S" ${FP_SCENES:+--scenes $FP_SCENES} \
                --out "$OUT/fingerprint-$S.json"
            rc=$?; [ -n "$pw" ] && wait "$pw"; (exit $rc) ;;
        econ)  # issue 8: EconomicGrasp on medium (resumes from its workdir; rerun until the AP table comes)
            W="$JAXGRASP_CACHE/runs/${ECON_RUN:-econ-gpu}"  # ECON_RUN: another run folder (an A/B beside it)
            timeout "${LIMIT:-560}" python -m jaxgrasp.train --config configs/economicgrasp.py:gpu --workdir "$W" \
                ${ECON_ARGS:-}
            cp "$W"/config.json "$W"/metrics.jsonl "$OUT"/ 2>/dev/null
            cp "$W"/eval.jsonl "$OUT"/ 2>/dev/null
            [ -d "$W/eval" ] && tar czf "$OUT/econ_eval.tgz" -C "$W" eval  # ap.json files + the dumps
            tail -2 "$W"/metrics.jsonl ;;
        refs)  # issue 8: the analytic baseline and the label oracle on medium's test frames (realsense), once
            # (the econ run scores them only after its own evaluation, which a time limit may cut off)
            for m in antipodal oracle; do
                D="$JAXGRASP_CACHE/refs/$m"
                timeout "${LIMIT:-300}" python -m jaxgrasp.baseline --root "$JAXGRASP_CACHE/medium" --dump "$D" \
                    --method "$m" --split all --camera realsense --quiet \
                && python -m jaxgrasp.evaluate --root "$JAXGRASP_CACHE/medium" --dump "$D" --split all \
                    --camera realsense --out "$OUT/ref_$m.json"
            done ;;
        table3)  # issue 9: the four Table III rows on ${SET:-medium} (medium_clean: clean depth), same budget;
            # msgeo = stage 2 fine-tuned from the ms run (stage 1); msft (not in the default ROWS) = the same fine-tuning
            # without Geo, the control for stage 2's extra epochs. EPOCHS overrides the rows' epochs
            # (a smaller equal budget). Resumes; a finished row (DONE) is skipped. Rerun until all are DONE.
            # ROWS: the rows in order, one after another (default "base ms geo msgeo"). LANES: rows in parallel
            # processes on the one card instead, lanes split by "|", each run in order, e.g.
            # LANES="ms msgeo|base geo msft": the card is saturated by one training (two share it at ~60 samples/s
            # together, session 14), but each row's ~100 s of start and compile and its detection overlap
            # another's training. msgeo / msft wait for ms's DONE (polling) in a lane without ms before them,
            # and never start from an unfinished ms (train.init_from takes its latest checkpoint).
            # A row takes ~240-330 s on an H100 after the ~310-360 s set (session 14: ms, geo, msgeo in ~1,030 s).
            # EVAL_STRIDE: every n-th test frame (eval.ann_stride); REFS=0: no baseline / oracle on the base row.
            # DETECT=1: no scoring inside the trainer (eval.enabled=False); `jaxgrasp.detect` writes the test
            # frames' dump (ANNS: frame ids, default all), then `jaxgrasp.evaluate` scores it here, on the test
            # scenes it was detected on, into t3-<set>-<row>/ap_gpu.json (SCORE=0: not; bench/table3.py then
            # scores the dump on scenes regenerated where it runs, which session 15 found to differ in their
            # poses' bits: bench/scene_fingerprint.py).
            # NODETECT="ms": with DETECT=1, those rows count as finished once trained (no dump yet; a later call
            # without NODETECT detects them), so a short budget goes to the rows after them.
            # The training's and detection's time limits end MARGIN s (default 30) before LIMIT: the trainer's
            # SIGTERM checkpoint and the final tar fit in (session 15 lost a call's results when they did not).
            # SHIP="ms msgeo": once trained, those rows' models (`jaxgrasp.train --export`: parameters and BatchNorm
            # statistics, no optimizer state; bench/ship.py: ~55 MiB in parts of 15 MiB) come back as
            # $OUT/model-<set>-<row>.part*, packed in the background while the lane goes on, so a trained row outlives
            # the machine even when its detection does not fit (sessions 17 and 18 lost +MS+Geo trained). Deferred to
            # the next call when $OUT would pass the run tool's 8 files or 64 MiB. Here: `python bench/ship.py unpack
            # DIR/model-<set>-<row>.part* --out M`, then `python -m jaxgrasp.detect --workdir M ...`.
            # Comes back as ONE file, $OUT/t3-<set>.tgz (the run tool returns at most 8 files a call, and no
            # folders as deep as dump/scene_*/realsense/): t3-<set>-<row>/ with config.json, metrics.jsonl,
            # eval.jsonl, log.txt and dump.tgz; `python bench/table3.py --results DIR` unpacks it.
            end=$((SECONDS + ${LIMIT:-560} - ${MARGIN:-30})); train_cache
            STAGE="$JAXGRASP_CACHE/t3out/$S"  # what comes back, tarred at the end
            # A row "<row>+<n>" (e.g. base+1) trains that row again with seed=n: the seed-to-seed spread.
            t3_ship() {  # $1 row, $2 its run folder: its model back once as $OUT/model-$S-$1.part* (SHIP)
                local row=$1 W=$2 name="model-$S-$1" left=$((end - SECONDS))
                [ -f "$W/SHIPPED" ] && return 0
                [ "$left" -ge 60 ] || { echo "$row: no time left to ship the model"; return 1; }
                rm -rf "$W/export" "$W/ship"
                timeout -k 10 $((left - 20)) python -m jaxgrasp.train --workdir "$W" --export "$W/export" \
                    && python bench/ship.py pack "$W/export" "$W/ship" --name "$name" || return 1
                (   flock 9  # lanes ship one at a time: the count below stays true
                    others=$(find "$OUT" -type f ! -name table3.txt ! -name "t3-$S.tgz" | wc -l)
                    parts=$(find "$W/ship" -type f | wc -l)
                    bytes=$(( $(du -sb "$OUT" | cut -f1) + $(du -sb "$W/ship" | cut -f1) + 8 * 1048576 ))  # +8 MiB: the tar
                    if [ $((others + parts + 2)) -le 8 ] && [ "$bytes" -le $((64 * 1048576)) ]; then
                        mv "$W/ship"/* "$OUT/" && touch "$W/SHIPPED" && echo "$row: model shipped ($parts parts)"
                    else
                        echo "$row: model not shipped in this call ($others files in OUT, $parts parts): the next call"
                    fi ) 9> "$STAGE/.ship.lock"
            }
            t3_row() {  # one row: train (resumable), detect; what comes back in $STAGE/t3-$S-$row/
                local row=$1 W="$JAXGRASP_CACHE/runs/t3-$S-${EPOCHS:-paper}-$1" left
                local cfg=${1%%+*}
                local MS="$JAXGRASP_CACHE/runs/t3-$S-${EPOCHS:-paper}-ms"
                local R="$STAGE/t3-$S-$row"
                local det=${DETECT:-0}; case " ${NODETECT:-} " in *" $row "*) det=0 ;; esac
                # finished: trained (DONE) and, with DETECT=1, its dump written (DUMPED) and scored (SCORED)
                t3_finished() { [ -f "$W/DONE" ] && { [ "$det" != 1 ] || { [ -f "$W/DUMPED" ] \
                    && { [ "${SCORE:-1}" = 0 ] || [ -f "$W/SCORED" ]; }; }; }; }
                t3_shipping() { [ -f "$W/DONE" ] && case " ${SHIP:-} " in *" $row "*) t3_ship "$row" "$W" & ;; esac; }
                if t3_finished; then echo "$row: done"; t3_shipping; return 0; fi
                if [ "$cfg" = msgeo ] || [ "$cfg" = msft ]; then
                    while [ ! -f "$MS/DONE" ] && [ $((end - SECONDS)) -ge 90 ]; do sleep 10; done
                    [ -f "$MS/DONE" ] || { echo "$row: ms not finished"; return 1; }
                fi
                t3_args "$row"
                left=$((end - SECONDS)); [ "$left" -lt 60 ] && { echo "$row: no time left"; return 1; }
                # SIGTERM from timeout: the trainer checkpoints the step it is on and exits 143; the next call resumes
                [ -f "$W/DONE" ] || { timeout -k 20 "$left" python -m jaxgrasp.train \
                    --config "configs/msgeograsp.py:$cfg-gpu" --workdir "$W" "${T3_ARGS[@]}" && touch "$W/DONE"; }
                cp "$W"/config.json "$W"/metrics.jsonl "$W"/eval.jsonl "$R/" 2>/dev/null
                t3_shipping
                if [ "$det" = 1 ] && [ -f "$W/DONE" ]; then
                    left=$((end - SECONDS))  # an incomplete dump resumes in the next call (--skip-existing)
                    # (timeout 0 would mean no limit: a spent budget skips the step)
                    [ -f "$W/DUMPED" ] || { [ "$left" -ge 20 ] && timeout -k 10 "$left" python -m jaxgrasp.detect \
                        --workdir "$W" --root "$JAXGRASP_CACHE/$S" --dump "$W/dump" --split all --camera realsense \
                        ${ANNS:+--anns $ANNS} --skip-existing --quiet && touch "$W/DUMPED"; }
                    # tarred again until the dump is whole (TARRED), then left as it is: ap_gpu.json is newer
                    if [ -d "$W/dump" ] && [ ! -f "$W/TARRED" ]; then
                        tar czf "$R/dump.tgz" -C "$W" dump && [ -f "$W/DUMPED" ] && touch "$W/TARRED"
                    fi
                    left=$((end - SECONDS))  # scored after the dump.tgz it scores (bench/table3.py checks the order)
                    if [ "${SCORE:-1}" != 0 ] && [ -f "$W/DUMPED" ] && [ ! -f "$W/SCORED" ] && [ "$left" -ge 20 ]; then
                        timeout -k 10 "$left" python -m jaxgrasp.evaluate --root "$JAXGRASP_CACHE/$S" --dump "$W/dump" \
                            --split all --camera realsense ${ANNS:+--anns $ANNS} --quiet --out "$R/ap_gpu.json" \
                            && touch "$W/SCORED"
                    fi
                fi
                t3_finished  # else: out of time, resumes
            }
            t3_lane() { local row; for row in $1; do mkdir -p "$STAGE/t3-$S-$row"
                t3_row "$row" >> "$STAGE/t3-$S-$row/log.txt" 2>&1 || break; done; wait; }  # wait: its ships
            mkdir -p "$STAGE"
            # never train on a set still being made (a `medium` step cut short by its LIMIT resumes first)
            complete "$JAXGRASP_CACHE/$S" \
                || { echo "table3: $JAXGRASP_CACHE/$S is not a complete set: run the medium step (SET=$S) first"; continue; }
            lanes="${LANES:-${ROWS:-base ms geo msgeo}}"
            IFS='|' read -ra lane_list <<< "$lanes"
            for lane in "${lane_list[@]}"; do t3_lane "$lane" & done
            wait
            for f in "$STAGE"/t3-"$S"-*/log.txt; do [ -f "$f" ] && { echo "== $f"; tail -n 6 "$f"; }; done
            tar czf "$OUT/t3-$S.tgz" -C "$STAGE" $(cd "$STAGE" && ls -d t3-"$S"-*/ 2>/dev/null) ;;
        rescore)  # issue 9: score dumps brought from elsewhere on this machine's own test scenes of their set.
            # RESCORE=DIR (carried; default .t3carry): DIR/t3-<set>.tgz, as `table3` returns them (t3-<set>-<row>/
            # dump.tgz). The scenes: the set's root in the cache if complete, else its test scenes alone
            # (scenes.train=0 labels=False derived=False, WORKERS processes). Per row t3-<set>-<row>/ap_gpu.json, the
            # antipodal baseline on the same frames (ref-antipodal-<set>.json) and the scenes' fingerprint
            # (fingerprint-<set>.json), back as ONE $OUT/t3-rescore.tgz; `python bench/table3.py --results DIR`
            # with the rows' folders and this tar in DIR uses them. ANNS: the dumps' frames.
            # Sets whose full root is complete go first (nothing to make). Not beside a `medium` step: both are
            # CPU-bound (session 16: the set missed its LIMIT and rescore's test scenes took 269 s beside it).
            end=$((SECONDS + ${LIMIT:-560} - ${MARGIN:-20}))
            RS="$JAXGRASP_CACHE/rescore"; mkdir -p "$RS/out"
            ready=(); unmade=()
            for tgz in "${RESCORE:-.t3carry}"/t3-*.tgz; do
                [ -f "$tgz" ] || continue
                RSET=$(basename "$tgz" .tgz); RSET=${RSET#t3-}
                if complete "$JAXGRASP_CACHE/$RSET"; then ready+=("$tgz"); else unmade+=("$tgz"); fi
            done
            [ $((${#ready[@]} + ${#unmade[@]})) -gt 0 ] || echo "rescore: no t3-<set>.tgz in ${RESCORE:-.t3carry}"
            for tgz in "${ready[@]}" "${unmade[@]}"; do
                RSET=$(basename "$tgz" .tgz); RSET=${RSET#t3-}; R="$JAXGRASP_CACHE/$RSET"
                if ! complete "$R"; then
                    R="$JAXGRASP_CACHE/${RSET}_test"; left=$((end - SECONDS))
                    complete "$R" || { [ "$left" -ge 30 ] && timeout -k 10 "$left" python -m jaxgrasp.synth \
                        --config "configs/synth.py:$RSET" --out "$R" --workers "${WORKERS:-$(nproc)}" --quiet \
                        scenes.train=0 labels=False derived=False; }
                    complete "$R" || { echo "$RSET: test scenes not complete"; continue; }
                fi
                [ -f "$RS/out/fingerprint-$RSET.json" ] \
                    || python bench/scene_fingerprint.py "$R" --out "$RS/out/fingerprint-$RSET.json"
                mkdir -p "$RS/in-$RSET" && tar xzf "$tgz" -C "$RS/in-$RSET"
                for d in "$RS/in-$RSET"/t3-"$RSET"-*/; do
                    row=$(basename "$d"); o="$RS/out/$row"; left=$((end - SECONDS))
                    [ -f "$d/dump.tgz" ] && [ ! -f "$o/ap_gpu.json" ] && [ "$left" -ge 20 ] || continue
                    mkdir -p "$o" && rm -rf "$d/dump" && tar xzf "$d/dump.tgz" -C "$d" \
                        && timeout -k 10 "$left" python -m jaxgrasp.evaluate --root "$R" --dump "$d/dump" --split all \
                            --camera realsense ${ANNS:+--anns $ANNS} --quiet --out "$o/ap_gpu.json.part" \
                        && mv "$o/ap_gpu.json.part" "$o/ap_gpu.json" && echo "$row: scored"
                done
                left=$((end - SECONDS)); A="$RS/antipodal-$RSET"
                [ -f "$RS/out/ref-antipodal-$RSET.json" ] || { [ "$left" -ge 30 ] && timeout -k 10 "$left" \
                    python -m jaxgrasp.baseline --root "$R" --dump "$A" --method antipodal --split all \
                        --camera realsense ${ANNS:+--anns $ANNS} --quiet \
                    && timeout -k 10 $((end - SECONDS > 1 ? end - SECONDS : 1)) python -m jaxgrasp.evaluate \
                        --root "$R" --dump "$A" --split all --camera realsense ${ANNS:+--anns $ANNS} --quiet \
                        --out "$RS/out/ref-antipodal-$RSET.json"; }
            done
            tar czf "$OUT/t3-rescore.tgz" -C "$RS/out" . ;;
        agreement)  # issue 5: analytic vs MJX agreement on a larger sample
            timeout 500 python bench/bench_validate.py --skip-speed --objects 0,12,24,40,64,80 --grasps 256 ;;
        *) echo "unknown step $s"; continue ;;
    esac > "$OUT/$s.txt" 2>&1
    echo "$s: rc $? -> $OUT/$s.txt"
done
