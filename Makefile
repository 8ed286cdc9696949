# Two entry points: `make demo` (main job) and `make test` (suite). Each creates .venv if missing.
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
STAMP  := $(VENV)/.installed-stamp
export OMP_NUM_THREADS ?= 1

.PHONY: demo test test-explore bench reproduce compare train train-chain train-apg train-stage1 clean

$(STAMP): pyproject.toml constraints.txt
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q -c constraints.txt -e '.[test]'
	@touch $(STAMP)

demo: $(STAMP)
	$(PY) -m examples.demo

# workers (pytest-xdist): the single-threaded distillation and training tests (5–40 s each) dominate the suite
test: $(STAMP)
	$(PY) -m pytest -n auto --maxprocesses=4 --dist worksteal tests

# the property tests with fresh random examples (make test's are fixed, for a reproducible verdict); by hand
test-explore: $(STAMP)
	HYPOTHESIS_PROFILE=explore $(PY) -m pytest -n auto --maxprocesses=4 --dist worksteal tests

bench: $(STAMP)
	$(PY) benchmarks/bench_ren.py
	$(PY) benchmarks/bench_certify.py
	$(PY) benchmarks/bench_quad.py
	$(PY) benchmarks/bench_flight.py
	$(PY) benchmarks/bench_train.py
	$(PY) benchmarks/bench_draws.py
	$(PY) benchmarks/bench_io.py
	$(PY) benchmarks/bench_recheck.py
	$(PY) benchmarks/bench_units.py
	$(PY) benchmarks/bench_small_gain.py
	$(PY) benchmarks/bench_feedforward.py
	$(PY) benchmarks/bench_sdp_solvers.py
	$(PY) benchmarks/bench_barrier_extend.py
	$(PY) benchmarks/bench_barrier_phase1.py
	$(PY) benchmarks/bench_barrier_hessian.py
	$(PY) benchmarks/bench_blas_threads.py
	$(PY) benchmarks/bench_limits.py
	$(PY) benchmarks/bench_limits_share.py
	$(PY) benchmarks/bench_limits_periods.py
	$(PY) benchmarks/bench_limits_gradient.py

comma      := ,
empty      :=
space      := $(empty) $(empty)
# every Q kept in models/ but the shipped one, DFBC alone and the shipped Q behind a low-pass on its surprise:
# the candidates for the Q beyond the rotor limit (docs/ngtc_experiments.md, *Two specialists* and after)
PAIR_CANDIDATES := zero,$(subst $(space),$(comma),$(addprefix models/,ngtc_apg.pt ngtc_distill_F_it1800.pt \
	ngtc_distill_H_it1500.pt ngtc_distill_J_it1400.pt ngtc_distill_R_it500.pt ngtc_distill_V_it200.pt \
	ngtc_distill_copy_A_it200.pt ngtc_distill_copy_F_it300.pt ngtc_distill_copy_O_it100.pt \
	ngtc_distill_split_OV10_it100.pt ngtc_distill_split_OV18_it200.pt ngtc_distill_split_OV2_it200.pt \
	ngtc_distill_split_OV7_it100.pt ngtc_gamma_W2_it150.pt ngtc_long_L1_it80.pt ngtc_stage1.pt \
	ngtc.pt@surprise_tau=0.01 ngtc.pt@surprise_tau=0.02 ngtc.pt@surprise_tau=0.05 ngtc.pt@surprise_tau=0.1))
PAIR_FRESH := --fresh-draw 192,110000
MISMATCHES := none,drag_x1.5,tau_x1.3,mass_x0.7,mass_x1.3,force_10N,force_15N
CTRLS      := dfbc,nmpc$(if $(wildcard models/ngtc.pt),$(comma)ngtc,)

# Every table and figure (DFBC and NMPC; NGTC too once models/ngtc.pt exists). 39–41 min on 2 cores (AMD EPYC, 2026-12-18, a clean clone); 27–30 min on 12-23's faster host, 38.5 with creating the environment and push-direction (6 min, added later that day).
reproduce: $(STAMP)
	$(if $(wildcard models/ngtc.pt),$(PY) -m verify.certify models/ngtc.pt --json results/ngtc_certificate.json > results/ngtc_certificate.txt,)
	$(PY) -m quad.evaluate --controllers $(CTRLS) --out results/table2/table2.json
	$(PY) -m quad.evaluate --controllers $(CTRLS) --trajectories hor_loop_inf,ver_loop_inf,lemniscate_inf \
		--crash-error 30 --out results/table2_no_cutoff/table2_no_cutoff.json
	$(PY) -m quad.evaluate --controllers $(CTRLS) --trajectories lissajous --lissajous-count 30 \
		--mismatch $(MISMATCHES) --out results/table3/table3.json --no-plots
	$(PY) -m quad.evaluate --controllers $(CTRLS) --trajectories lissajous --lissajous-count 30 \
		--mismatch drag_x0.5,drag_x0 --out results/table3_drag/table3_drag.json --no-plots
	$(PY) -m quad.evaluate --controllers $(CTRLS) --trajectories circle_fig2 --out results/fig2/fig2.json
	$(PY) -m quad.evaluate --controllers $(CTRLS) --trajectories circle_fig3 --mismatch force_15N_window \
		--crash-error 30 --out results/fig3/fig3.json
	$(PY) -m quad.experiments contraction --controllers $(subst nmpc$(comma),,$(CTRLS)) --out results/contraction/contraction.json
	$(foreach m,drag_x1.5 tau_x1.3 mass_x0.7 mass_x1.3,$(PY) -m quad.experiments contraction --mismatch $(m) \
		--controllers $(subst nmpc$(comma),,$(CTRLS)) --out results/contraction/contraction_$(m).json &&) true
	$(PY) -m quad.experiments prior --out results/prior/prior.json
	$(PY) -m quad.experiments inner-copy --out results/inner_copy/inner_copy.json
	$(PY) -m quad.experiments feedforward-bound --out results/feedforward_bound/feedforward_bound.json
	$(PY) -m quad.experiments sensitivity --out results/sensitivity/sensitivity.json
	$(PY) -m quad.experiments neighbours --out results/neighbours/neighbours.json \
		--controllers dfbc,ngtc,ngtc:models/ngtc_distill_split_OV10_it100.pt,ngtc:models/ngtc_distill_split_OV2_it200.pt,ngtc:models/ngtc_distill_V_it200.pt,ngtc:models/ngtc_distill_copy_F_it300.pt,ngtc:models/ngtc_distill_copy_A_it200.pt
	$(if $(wildcard models/ngtc.pt),$(PY) -m quad.experiments channels --out results/channels/channels.json,)
	$(if $(wildcard models/ngtc.pt),$(PY) -m quad.experiments surprise-filter --out results/surprise_filter/surprise_filter.json,)
	$(if $(wildcard models/ngtc.pt),$(PY) -m quad.experiments output-bound --out results/output_bound/output_bound.json,)
	$(if $(wildcard models/ngtc.pt),$(PY) -m quad.experiments small-gain --out results/small_gain/small_gain.json,)
	$(if $(wildcard models/ngtc.pt),$(PY) -m quad.experiments push-direction --out results/push_direction/push_direction.json,)
	$(PY) -m quad.experiments nmpc-labels --model models/ngtc_distill_V_it200.pt --out results/nmpc_labels/nmpc_labels.json
	$(PY) -m quad.experiments nmpc-fit --model models/ngtc_distill_V_it200.pt --config configs/ngtc_distill_V.json \
		--out results/nmpc_fit/nmpc_fit.json
	$(if $(wildcard models/ngtc.pt),$(PY) -m quad.experiments specialist-pair --out results/specialist_pair/specialist_pair.json \
		--candidates $(PAIR_CANDIDATES) $(PAIR_FRESH),)
	$(if $(wildcard models/ngtc.pt),$(PY) -m quad.experiments specialist-pair $(PAIR_FRESH) \
		--out results/specialist_pair/specialist_pair_tau005.json --candidates models/ngtc.pt@surprise_tau=0.05,)
	$(PY) -m quad.experiments eights --out results/eights/eights.json \
		--controllers dfbc,ngtc,ngtc:models/ngtc_distill_V_it200.pt,ngtc:models/ngtc_distill_R_it500.pt,ngtc:models/ngtc_distill_J_it1400.pt,ngtc:models/ngtc_apg.pt,ngtc:models/ngtc_long_L1_it80.pt,ngtc:models/ngtc_gamma_W2_it150.pt
	$(PY) -m quad.experiments mirror --out results/mirror/mirror.json \
		--controllers dfbc,ngtc,ngtc:models/ngtc_distill_V_it200.pt,ngtc:models/ngtc_distill_R_it500.pt,ngtc:models/ngtc_distill_J_it1400.pt,ngtc:models/ngtc_apg.pt,ngtc:models/ngtc_gamma_W2_it150.pt,ngtc:models/ngtc_distill_F_it1800.pt
	$(PY) -m quad.selection models/ngtc_distill_split_OV10_it100.pt models/ngtc_distill_split_OV7_it100.pt \
		models/ngtc_distill_split_OV2_it200.pt \
		models/ngtc_distill_V_it200.pt models/ngtc_distill_copy_O_it100.pt models/ngtc_distill_copy_F_it300.pt \
		models/ngtc_distill_copy_A_it200.pt models/ngtc_distill_R_it500.pt models/ngtc_distill_J_it1400.pt \
		models/ngtc_apg.pt --out results/selection/selection.json
	$(PY) -m examples.youla_pendulum
	$(PY) -m examples.youla_linear
	$(PY) -m examples.youla_linear --base lqi
	$(PY) -m examples.youla_linear --base lqg
	$(PY) benchmarks/bench_quad.py
	@echo "--- what moved against the committed results (make compare; informational, does not fail the run):"
	-$(PY) -m quad.compare_results

# After `make reproduce`: every regenerated number against the committed one (git HEAD), times left out; exit 1
# where one moved beyond 1e-6 relative (quad/compare_results.py)
compare: $(STAMP)
	$(PY) -m quad.compare_results

# The shipped NGTC model: student split_OV18 — split_OV10 (models/ngtc_distill_split_OV10_it100.pt,
# configs/ngtc_distill_split_OV10.json: split_OV2 fine-tuned on the split teachers split_OV2 / copy_O) fine-tuned on
# the same split with split_OV10 itself as the teacher within the rotor limit, on 768 training references, seed 1
# (configs/ngtc_distill_split_OV18.json; ships runs/ngtc_distill_split_OV18/best.pt), ~11 min on one core here
# (teachers 4.6 min); resumable. train-apg regenerates the analytic-policy-gradient model models/ngtc_apg.pt (~8 min
# from stage 1), train-stage1 that model's starting point from scratch (~14 min).
train: $(STAMP)
	$(PY) -m quad.train --config configs/ngtc_distill_split_OV18.json
	cp runs/ngtc_distill_split_OV18/best.pt models/ngtc.pt

# The whole lineage from a fresh REN (stage 1 → APG → L1, W2 → F, H → J → R → V → copy_A → copy_F → copy_O →
# split_OV2 → split_OV10 → split_OV18), reading none of the shipped
# checkpoints: products under runs/chain/models, resumable (run it again after an interruption); quad/chain.py.
train-chain: $(STAMP)
	$(PY) -m quad.chain --out runs/chain --workers 2

train-apg: $(STAMP)
	$(PY) -m quad.train --config configs/ngtc.json
	cp runs/ngtc/best.pt models/ngtc_apg.pt

train-stage1: $(STAMP)
	$(PY) -m quad.train --config configs/ngtc_drag_lr1.json
	cp runs/ngtc_stage1/best.pt models/ngtc_stage1.pt

clean:
	rm -rf $(VENV) build *.egg-info .pytest_cache .hypothesis
