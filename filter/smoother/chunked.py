"""The batch smoother over consecutive chunks joined by Gaussian marginals, at a cost and memory
linear in the length (docs/filters_smoother.md, section Chunked batch)."""

from __future__ import annotations

import time

import numpy as np

from filter.smoother.config import MARGINALS_EVERY
from filter.smoother.graph import _GraphBuilder, _progress, _segment_graph, _with_factors
from filter.smoother.initial import (
    _chunk_ends,
    _chunked_initial_values,
    _guess_segment,
    _init_needs_chunks,
    _start_state,
)
from filter.smoother.lm import RELATIVE_ERROR_TOL, SOLVED, _first_line, _optimize
from filter.smoother.marginals import _batch_marginals, _Gaussian, _marginal_on
from filter.smoother.measurements import _Measurements
from filter.smoother.prepare import _Prepared
from filter.smoother.result import SmootherResult, _Solve
from lio.status import OK, RunStatus, Status


def _run_chunked(run: _Solve) -> SmootherResult:
    """Batch over consecutive chunks of ``batch_chunk_s`` at a cost and memory linear in the length
    (:class:`_Chunks`; docs/filters_smoother.md, section Chunked batch): with a lookahead
    (``batch_chunk_lookahead_s`` > 0) each chunk is solved once with the next factors and passes its
    marginal on; without, a forward pass solves each chunk with the marginal of the ones before on its
    separator and a backward pass re-solves each with the marginal of the ones after too.
    ``initial_error`` / ``final_error``: the chunks' own factors at the forward initial values / the
    solution, summed; ``iterations``: of every solve; ``factors``: the chunks' own; marginals: of each
    chunk's final graph (positions relative to its first keyframe). A failed solve stops (the rest as
    solved so far or guessed; status ``optimizer_failed: at T s: ...``)."""
    prep, meas = run.prep, run.meas
    gb = _GraphBuilder(prep, run.cfg)
    K = prep.kf.shape[0]
    timings, counters = dict(run.timings), dict(run.counters)
    warnings: list[str] = []
    ch = _Chunks(gb, meas, counters, run.progress)
    s, n_init_chunked, n_factors = ch.s, 0, 0
    t0 = time.perf_counter()
    try:
        if run.cfg.batch_chunk_lookahead_s > 0:
            n_init_chunked, n_factors = ch.lookahead(prep, warnings)
        else:
            n_init_chunked, n_factors, last = ch.forward(prep, warnings)
            ch.backward(last)
    except (_ChunkFailed, RuntimeError, np.linalg.LinAlgError) as exc:
        where = f"at {prep.t_kf[ch.bounds[ch.current][0]]:.1f} s: "
        why = exc.status.detail if isinstance(exc, _ChunkFailed) else f"{exc.__class__.__name__}: {_first_line(exc)}"
        ch.status = RunStatus(Status.OPTIMIZER_FAILED, where + why)
        ch.final_errors[:] = np.nan
        ch.stitch()
        if not np.all(np.isfinite(s["p"])):
            first = int(np.argmax(~np.all(np.isfinite(s["p"]), axis=1)))
            _guess_segment(prep, meas, s, max(first - 1, 0), K - 1)
    timings["optimize_s"] = time.perf_counter() - t0
    counters.update(run.factor_counts(n_factors, gb.variables_per_keyframe * K))
    counters.update(batch_chunks=len(ch.bounds), init_chunked=int(n_init_chunked > 0))
    fit = {"status": ch.status, "counters": counters, "final_error": float(np.sum(ch.final_errors))}
    fit.update(initial_error=ch.initial_error, iterations=ch.iterations, timings=timings)
    return run.result("batch", s, fit, ch.p_sig, ch.yaw_sig, warnings)


class _ChunkFailed(Exception):
    """A chunk's solve failed with ``status`` (``OPTIMIZER_FAILED``)."""

    def __init__(self, status: RunStatus) -> None:
        super().__init__(str(status))
        self.status = status


class _Chunks:
    """The chunks ``[a, b]`` of a chunked batch (consecutive, sharing their boundary keyframes), the
    solution ``s`` and the fit of the final solves.

    A network factor belongs to the chunk of its later keyframe ``j``; one that straddles a boundary
    ``a`` brings the pose of its ``i < a`` into the chunk (``sep[c]``). Chunk c's prior from the past
    (``prior[c]``) and the one of chunk c - 1 from the future (``future[c - 1]``) are Gaussians on
    the separator: those poses and ``X, V, B(a)`` (and ``N(a)`` with ``network_bias``). The chunks' own
    factors do not change under a translation of all positions, so the translation is left out of the
    priors from the past (a weak absolute position under stiff IMU chains makes Cholesky fail) and the
    position of ``X(a)`` is pinned instead (:meth:`pin`); :meth:`stitch` joins the chunks' positions.
    With the only absolute position at keyframe 0, this is the same optimum."""

    FORWARD_RELATIVE_TOL = 1e-3

    def __init__(self, gb: _GraphBuilder, meas: _Measurements, counters: dict[str, int], progress: bool):
        self.gb, self.cfg, self.meas, self.counters, self.progress = gb, gb.cfg, meas, counters, progress
        K = gb.prep.kf.shape[0]
        L = max(1, int(round(self.cfg.batch_chunk_s / self.cfg.keyframe_dt_s)))
        self.bounds = list(_chunk_ends(0, K - 1, L))
        n = len(self.bounds)
        self.sep = [np.unique(meas.i[(meas.i < a) & (meas.j > a)]) for a, _ in self.bounds]
        self.prior: list[_Gaussian | None] = [None] * n
        self.future: list[_Gaussian | None] = [None] * n
        self.p_start = np.full((n, 3), np.nan)  # each chunk's own solution at its first keyframe
        self.s = _start_state(gb.prep)
        if gb.bias_sigma is not None:
            self.s["n"] = np.zeros((K, 3))  # the network's Gauss-Markov error N(k), from zero
        self.status: RunStatus = OK
        self.iterations, self.current, self.look_end = 0, 0, 0
        self.initial_error, self.final_errors = 0.0, np.zeros(n)
        marg = self.cfg.marginals
        self.p_sig = np.full((K, 3), np.nan) if marg else None
        self.yaw_sig = np.full(K, np.nan) if marg else None

    def separator(self, c: int) -> list[int]:
        """The keys of chunk c's separator from the chunk before (with ``N(a)`` where there are ``N`` keys)."""
        gb, a = self.gb, self.bounds[c][0]
        own = [gb.X(a), gb.V(a), gb.B(a)] + ([] if gb.bias_sigma is None else [gb.N(a)])
        return [gb.X(int(i)) for i in self.sep[c]] + own

    def own(self, c: int):
        """Chunk c's own factors (each factor of the whole graph is in one chunk)."""
        a, b = self.bounds[c]
        net = self.meas.j <= b if c == 0 else (self.meas.j > a) & (self.meas.j <= b)
        return _segment_graph(self.gb, self.meas, self.s, a, b, None if c == 0 else [], net=net)

    def pin(self, k: int):
        """Holds the position of ``X(k)`` at its value in ``s`` (1 mm), nothing else."""
        gtsam, gb = self.gb.gtsam, self.gb
        A = np.hstack([np.zeros((3, 3)), np.eye(3) / 1e-3])
        lin = gtsam.Values()
        lin.insert(gb.X(k), gtsam.Pose3(gtsam.Rot3(self.s["R"][k]), self.s["p"][k]))
        jf = gtsam.JacobianFactor(gb.X(k), A, np.zeros(3), gtsam.noiseModel.Unit.Create(3))
        return gtsam.LinearContainerFactor(jf, lin)

    def anchor(self, c: int) -> list | None:
        """The prior on ``X, V, B(a)`` alone and the pin (for the chunked initial values, solved without
        ``N`` keys)."""
        prior = self.prior[c]
        if prior is None:
            return None
        gb, a = self.gb, self.bounds[c][0]
        return [prior.only([gb.X(a), gb.V(a), gb.B(a)]).factor(gb), self.pin(a)]

    def graph(self, c: int, own, with_future: bool = True):
        """Chunk c's own factors with its priors (and the position pin at ``a`` after the first chunk)."""
        graph = self.gb.gtsam.NonlinearFactorGraph()
        graph.push_back(own)
        prior, future = self.prior[c], self.future[c] if with_future else None
        if prior is not None:
            graph.add(prior.factor(self.gb))
            graph.add(self.pin(self.bounds[c][0]))
        if future is not None:
            graph.add(future.factor(self.gb))
        return graph

    def solve(self, c: int, initial: bool):
        """LM on chunk c (:meth:`graph`); the solution into ``s``. Returns its own factors, the graph
        and the solution. The forward solves that are solved again (all but the last chunk's) stop at a
        relative error decrease of ``FORWARD_RELATIVE_TOL``: they give linearisation points and starts."""
        own = self.own(c)
        graph = self.graph(c, own)
        again = initial and c < len(self.bounds) - 1
        return own, graph, self.optimize(c, graph, own, self.bounds[c][1], initial, loose=again)

    def optimize(self, c: int, graph, own, e: int, initial: bool, loose: bool):
        """LM on ``graph`` over keyframes ``a .. e`` of chunk c and its separator poses, started from
        ``s``; keyframes ``a .. e`` of the solution (after ``a`` but in the first chunk: the separator
        is the chunk before's) into ``s``, its first position and own error recorded; LM keeps a damping
        it had to raise (``keep_damping``). ``loose``: to ``FORWARD_RELATIVE_TOL``, and a
        ``max_iterations`` stop is not the run's status."""
        gb, s, a = self.gb, self.s, self.bounds[c][0]
        ks, sep = range(a, e + 1), [int(i) for i in self.sep[c]]
        values = gb.values(ks, s["R"], s["p"], s["v"], s["bg"], s["ba"], s.get("n"))
        for i in sep:
            values.insert(gb.X(i), gb.gtsam.Pose3(gb.gtsam.Rot3(s["R"][i]), s["p"][i]))
        if initial:
            self.initial_error += float(own.error(values))
        key_dims = gb.key_dims(ks) + [(gb.X(i), 6) for i in sep]
        tol = max(RELATIVE_ERROR_TOL, self.FORWARD_RELATIVE_TOL) if loose else None
        result, _, _, iterations, status = _optimize(
            graph, values, key_dims, self.cfg, self.counters, keep_damping=True, relative_error_tol=tol
        )
        self.iterations += iterations
        if status.status not in SOLVED:
            raise _ChunkFailed(status)
        if status.status is Status.MAX_ITERATIONS and not loose:
            self.status = status
        gb.read(result, ks if c == 0 else range(a + 1, e + 1), s)
        self.p_start[c] = result.atPose3(gb.X(a)).translation()
        self.final_errors[c] = float(own.error(result))
        return result

    def ahead(self, c: int) -> tuple[int, np.ndarray]:
        """The lookahead of chunk c: its last keyframe ``e`` and the mask of the network factors ending
        in ``(b, e]`` (after the chunk's last keyframe ``b``)."""
        b, K = self.bounds[c][1], self.gb.prep.kf.shape[0]
        e = min(K - 1, b + int(round(self.cfg.batch_chunk_lookahead_s / self.cfg.keyframe_dt_s)))
        return e, (self.meas.j > b) & (self.meas.j <= e)

    def solve_ahead(self, c: int, prep: _Prepared, warnings: list[str], sigma_bg: float) -> tuple[bool, int]:
        """Chunk c solved once with the factors of its lookahead (:meth:`ahead`); the solution into ``s``
        (the lookahead's the next chunk's start), its marginal on the next separator from its own
        factors and priors at that solution (``prior[c + 1]``). Returns (chunked initial values, own
        factors)."""
        gb, s, (a, b) = self.gb, self.s, self.bounds[c]
        chunked = False
        if c > 0 and self.look_end > a:  # the chunk before's lookahead is this chunk's start
            if self.look_end < b:
                _guess_segment(prep, self.meas, s, self.look_end, b)
        else:
            chunked = _chunk_initial_values(gb, prep, self.cfg, self.meas, s, a, b, self.anchor(c), sigma_bg, warnings)
        own = self.own(c)
        past = self.graph(c, own, with_future=False)
        graph, e = past, b
        if c + 1 < len(self.bounds):
            e, net = self.ahead(c)
            _guess_segment(prep, self.meas, s, b, e)
            graph = _with_factors(gb, past)
            graph.push_back(_segment_graph(gb, self.meas, s, b, e, [], net=net))
        self.look_end = e
        result = self.optimize(c, graph, own, e, initial=True, loose=False)
        self.marginals(c, graph, result)
        if c + 1 < len(self.bounds):
            self.prior[c + 1] = _marginal_on(gb, past, result, self.separator(c + 1)).position_free()
        return chunked, int(own.size())

    def lookahead(self, prep: _Prepared, warnings: list[str]) -> tuple[int, int]:
        """Every chunk in order, each solved once (:meth:`solve_ahead`); the positions stitched.
        Returns the number of chunks with chunked initial values and of own factors."""
        n = len(self.bounds)
        n_init_chunked = n_factors = 0
        sigma_bg = self.gb.prep.bias_g0_sigma
        for c in _progress(range(n), self.progress, n, "batch chunks"):
            self.current = c
            chunked, size = self.solve_ahead(c, prep, warnings, sigma_bg)
            n_init_chunked, n_factors = n_init_chunked + chunked, n_factors + size
            if c + 1 < n:
                b = self.bounds[c][1]
                prior = self.prior[c + 1]
                sigma_bg = prior.tilt_bias_g_sigma(self.gb.B(b), self.s["R"][b][2]) if prior is not None else sigma_bg
        self.stitch()
        return n_init_chunked, n_factors

    def forward(self, prep: _Prepared, warnings: list[str]) -> tuple[int, int, tuple]:
        """Solve the chunks in order, each passing its marginal on the next separator on. Returns the
        number of chunks with chunked initial values, of own factors, and the last chunk's solve."""
        gb, n = self.gb, len(self.bounds)
        n_init_chunked = n_factors = 0
        sigma_bg = prep.bias_g0_sigma
        for c in _progress(range(n), self.progress, n, "batch chunks, forward"):
            self.current = c
            a, b = self.bounds[c]
            anchor = self.anchor(c)
            n_init_chunked += _chunk_initial_values(
                gb, prep, self.cfg, self.meas, self.s, a, b, anchor, sigma_bg, warnings
            )
            own, graph, result = self.solve(c, initial=True)
            n_factors += int(own.size())
            if c + 1 < n:
                prior = _marginal_on(gb, graph, result, self.separator(c + 1))
                sigma_bg = prior.tilt_bias_g_sigma(gb.B(b), self.s["R"][b][2])
                self.prior[c + 1] = prior.position_free()
        return n_init_chunked, n_factors, (own, graph, result)

    def backward(self, last: tuple) -> None:
        """Re-solve the chunks from the last but one to the first, each with the marginal of the chunks
        after (their own factors, from their final solves), then the last chunk again with a prior from
        the final solve before it; the marginals; the positions stitched."""
        gb, n = self.gb, len(self.bounds)
        after, refreshed = last, None
        for c in _progress(range(n - 2, -1, -1), self.progress, n - 1, "batch chunks, backward"):
            self.current = c
            fut = self.future[c + 1]
            future = _with_factors(gb, after[0], None if fut is None else fut.factor(gb))
            self.future[c] = _marginal_on(gb, future, after[2], self.separator(c + 1))  # no position information
            after = self.solve(c, initial=False)
            self.marginals(c, after[1], after[2])
            if c == n - 2:
                past = self.graph(c, after[0], with_future=False)
                refreshed = _marginal_on(gb, past, after[2], self.separator(c + 1)).position_free()
        if refreshed is not None:
            self.current = n - 1
            self.prior[n - 1] = refreshed
            self.shift_to_start(n - 1)  # the chunk before moved its last keyframe
            last = self.solve(n - 1, initial=False)
        self.marginals(n - 1, last[1], last[2])
        self.stitch()

    def marginals(self, c: int, graph, result) -> None:
        """With ``marginals``: the sigmas of chunk c's queried keyframes from its final graph."""
        if self.p_sig is None or self.yaw_sig is None:
            return
        a, b = self.bounds[c]
        every, K = MARGINALS_EVERY, self.gb.prep.kf.shape[0]
        ks = range(a + (-a) % every, b if b < K - 1 else K, every)
        note = _batch_marginals(self.gb, graph, result, ks, self.p_sig, self.yaw_sig)
        self.status = self.status.with_note(note) if note and note not in self.status.detail else self.status

    def shift_to_start(self, c: int) -> None:
        """Shift chunk c's positions after its first keyframe ``a`` by ``p(a)`` in ``s`` minus its own
        solution's ``p(a)``: its own factors are translation-free, so this is its solution, joined on."""
        a, b = self.bounds[c]
        if np.all(np.isfinite(self.p_start[c])):
            self.s["p"][a + 1 : b + 1] += self.s["p"][a] - self.p_start[c]
            self.p_start[c] = self.s["p"][a]

    def stitch(self) -> None:
        """Join each chunk's positions to the chunk before at its first keyframe (:meth:`shift_to_start`)."""
        for c in range(1, len(self.bounds)):
            self.shift_to_start(c)


def _chunk_initial_values(
    gb, prep, cfg, meas, s, a: int, b: int, anchor: list | None, sigma_bg: float, warnings: list[str]
) -> bool:
    """Initial values of keyframes ``a + 1 .. b`` from the solved state at ``a`` in ``s``: the single-pass
    guess (:func:`_guess_segment`) if trusted (``sigma_bg`` over the chunk: the priors' gyro-bias sigma,
    or the tilting part of the past's, since a yaw drift of the guess also turns the measured velocities
    it integrates), else chunked (:func:`_chunked_initial_values` without ``N`` keys, anchored by
    ``anchor``); ``True`` when chunked."""
    if _init_needs_chunks(cfg, sigma_bg, float(prep.t_kf[b] - prep.t_kf[a])):
        start = {name: x[a].copy() for name, x in s.items()}
        try:
            _chunked_initial_values(gb.without_bias(), prep, cfg, meas, s, a, b, anchor)
            if all(np.all(np.isfinite(x[a : b + 1])) for x in s.values()):
                return True
            raise RuntimeError("non-finite chunk solution")
        except Exception as exc:  # noqa: BLE001 - fall back to the integrated guess
            warnings.append(
                f"chunked initialisation failed ({exc.__class__.__name__}) at {prep.t_kf[a]:.1f} s; "
                "initial values from gyro integration"
            )
            for name, x in s.items():
                x[a] = start[name]
    _guess_segment(prep, meas, s, a, b)
    return False
