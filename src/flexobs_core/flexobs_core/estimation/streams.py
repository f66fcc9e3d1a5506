"""The stream layer of :class:`~flexobs_core.estimation.estimator.EstimatorCore`: parts in,
fused events out, with the history for re-filtering (the filter arithmetic is the core's
``_filter``).

Fusion (issue #17).  Every part is an event at its own stamp: a real robot's encoder, strain
DAQ and motor-current drivers have their own rates and clocks, and their stamps never coincide.
Parts of one stamp form one group; a group waits (at most ``fusion_window`` of stamp time, or as
long as a stream is delivered behind, up to ``lag_window``: ``_delivery``) only for the streams
that usually share its stamps (the simulated plant's three topics) and have not moved past it nor
fallen silent; then it is fused (without a part those streams carry: its output is ``partial``): a time update (RK4 substeps of the reduced
model over any interval) to its stamp, and a correction with the rows it carries (angles,
curvatures, or both: ``Observer.update(y, rows)``).  Torques are inputs: zero-order held from
their own stamp (a torque part alone is an input change at its stamp, ``torque_events``); their
noise enters Q as one held sample over a whole hold, or as white noise of the same strength over
a part of a hold (``Observer.torque_noise``).  Equal stamps on all three streams (the simulated
plant, a bag of it) give exactly the synchronous filter of the paper (``Observer.step``).
A part older than the last fused event but within ``lag_window`` of the newest stamp is fused in
order: back to the state saved before the first event at or after its stamp, then every event
from there again (``refiltered_parts``; at most ``max_history`` events kept; the events fused
again are counted once, as fused last).  Older parts, and a
second part of a kind already fused at a stamp, are ``late_parts`` / ``duplicate_parts``; a part
stamped more than ``future_tolerance`` after the newest is ``future_parts``.  A stream without a
part for ``sensor_timeout`` is silent (``stream_silences``, ``status()["silent_streams"]``): the
others go on (the covariance grows where it informed the state); torques older than
``torque_timeout`` are stale: the last stays held (``torque_stale_predictions``), its variance
growing as a random walk in Q (``torque_stale_sigma``, ``torque_stale_growth``).  A part with
NaN/Inf is ``nonfinite_parts``, one with the wrong number of values ``bad_size_parts``, one whose
names do not match the mechanism's ``bad_name_parts`` (names are matched and reordered; empty
names = the expected order).  Skipped parts never reach
the filter and never raise.  Memory is bounded whatever arrives (``max_pending`` waiting
stamps, ``max_history`` saved events).
"""
from __future__ import annotations

import math
from collections import deque

import numpy as np

from flexobs_core.estimation.config import _F8, KINDS

_MEMOS = ("_Aq", "_Dq", "_Aq_t", "_Dq_t")   # Observer's Jacobian memos (saved for re-filtering)


class StreamFusion:
    """Mixin of :class:`EstimatorCore`: stamp grouping, waiting, late parts (re-filtering),
    silences and time jumps.  Uses the core's ``cfg``, ``counters``, ``obs`` and ``_fuse``."""

    def _reset_stream(self) -> None:
        self._pending: dict[int, dict[str, np.ndarray]] = {}
        self._last_stamp: int | None = None
        self._t0_ns: int | None = None
        self._held: np.ndarray | None = None
        self._need_init = True
        self._late_streak = 0
        self._ahead = None   # (stamp predicted to, snapshot before the prediction)
        self._rejected_streak = 0     # consecutive samples rejected by a gate
        self._since_init = 0          # samples filtered since the last initialisation
        self._q_ref = None            # angles, their variances: the last estimate's (plausibility)
        self._last_meas = None        # stamp of the last measurement event fused
        self._last_full = False       # the last event was a full sample (predict_ahead)
        self._held_stamp = None       # stamp of the held torques
        self._newest_estimated = None  # newest stamp counted in samples_estimated
        self._tau_period = None       # ns between the last two torque samples (their hold)
        self._seen: dict[str, int] = {}    # newest stamp per kind
        self._co: dict[str, bool] = {}     # per kind: its last part shared its stamp with another
        self._newest = None           # newest accepted stamp (any kind)
        self._resume = None           # first stamp after every stream was silent (or the first)
        self._silent: set[str] = set()
        self._wait: dict[str, int] = {}   # per kind delivered behind: how long its groups wait
        self._hist: deque = deque()   # (stamp, parts, state before, counted) of the fused events
        self._hist_floor = -(1 << 62)  # no re-filtering at or before this stamp
        self._jump_streak, self._jump_last, self._jump_kinds = 0, 0, set()

    # ------------------------------------------------------------------ input
    def add(self, kind: str, stamp_ns: int, names, values) -> list[dict]:
        """One measurement part; returns the outputs it completed (0 or 1 dicts)."""
        c = self.counters
        c["parts_received"] += 1
        exp = self.expected.get(kind) if type(kind) is str else None
        if exp is None:
            c["bad_kind_parts"] += 1
            return []
        try:
            stamp = int(stamp_ns)
            vals = values if type(values) is np.ndarray and values.dtype is _F8 and values.ndim == 1 \
                else np.asarray(values, dtype=float).reshape(-1)
        except (TypeError, ValueError):
            c["bad_size_parts"] += 1
            return []
        if vals.size != len(exp):
            c["bad_size_parts"] += 1
            return []
        if names is not None and type(names) is not list:
            names = list(names)
        if names and names != exp:
            if sorted(names) != sorted(exp) or len(set(names)) != len(names):
                c["bad_name_parts"] += 1
                return []
            vals = vals[[names.index(n) for n in exp]]
        if not all(map(math.isfinite, vals.tolist())):
            c["nonfinite_parts"] += 1
            return []
        return self._accept(kind, stamp, vals)

    def reject_clock(self, kind: str) -> None:
        """Count a part the caller refused for its stamp (too far from its clock):
        ``clock_rejected_parts``."""
        self.counters["parts_received"] += 1
        self.counters["clock_rejected_parts"] += 1

    def reject(self, kind: str) -> None:
        """Count a part that could not even be decoded (e.g. corrupt bytes): ``undecodable_parts``."""
        self.counters["parts_received"] += 1
        self.counters["undecodable_parts"] += 1

    # ------------------------------------------------------------------ stream layer
    def _accept(self, kind: str, stamp: int, vals: np.ndarray) -> list[dict]:
        """Stamp sanity, then the part waits in its stamp's group (or is fused late)."""
        c = self.counters
        newest = self._newest
        if newest is not None and stamp > newest + self._future_ns:
            c["future_parts"] += 1
            return self._bad_stamp(kind, stamp)
        if newest is not None and self.cfg.wait_for_late_streams:
            self._delivery(kind, newest - stamp)
        last = self._last_stamp
        if last is not None and stamp <= last:
            if stamp < self._newest - self._lag_ns or not self._hist or stamp <= self._hist_floor:
                c["late_parts"] += 1
                return self._bad_stamp(kind, stamp)
            self._jump_streak = 0
            return self._refilter(kind, stamp, vals)
        self._jump_streak = 0
        pending = self._pending
        parts = pending.get(stamp)
        if parts is None:
            if len(pending) >= self.cfg.max_pending:    # release the oldest, bounded memory
                c["pending_overflow"] += 1
                out = self._release(force=min(pending))
            else:
                out = []
            parts = pending[stamp] = {}
        elif kind in parts:
            c["duplicate_parts"] += 1
            return []
        else:
            out = []
        parts[kind] = vals
        c["parts_accepted"] += 1
        seen = self._seen
        if kind not in seen or stamp > seen[kind]:
            seen[kind] = stamp
        if newest is None or stamp > newest:
            self._newest = stamp
            if newest is None or stamp - newest > self._timeout_ns:
                self._resume = stamp          # after a silence of every stream: none is silent yet
            self._check_silence()
        return out + self._release()

    def _bad_stamp(self, kind: str, stamp: int) -> list[dict]:
        """A part out of the accepted time range: ``time_jump_parts`` of them in a row whose
        stamps do not decrease (a timeline of their own), among them parts of every stream that
        is not silent, mean time jumped: start again.  (One stream late alone is not a jump: a
        caller that fell behind and drains one topic's backlog after the others' delivers its
        parts late, in order, while the other streams are on time: counted, never a reset.)"""
        if self._jump_streak and stamp >= self._jump_last:
            self._jump_streak += 1
            self._jump_kinds.add(kind)
        else:
            self._jump_streak = 1
            self._jump_kinds = {kind}
        self._jump_last = stamp
        if self._jump_streak >= self.cfg.time_jump_parts and \
                all(k in self._jump_kinds for k in KINDS if k in self._seen and not self._is_silent(k)):
            self._time_jump()
        return []

    def _delivery(self, kind: str, behind: int) -> None:
        """A stream delivered ``behind`` ns of stamp time after the newest part: beyond
        fusion_window (and within lag_window: older parts are not fused anyway), its groups wait
        that long (+ fusion_window, at most lag_window) for it from now on; a part of it on time
        again ends that.  Why: a caller that fell behind drains its topics in turn (the node's
        pump: one message of each), which keeps a skew between them as it was; a stream skewed
        past fusion_window then had every group fused without it and re-filtered when its part
        came (a re-filtering per sample, which kept the caller behind: the replayed node of
        docs/fusion.md that fused 1461 of 1501 samples without one part first).  Waiting costs
        latency only while the skew lasts."""
        w = self._wait
        if self._window_ns < behind <= self._lag_ns:
            if behind + self._window_ns > w.get(kind, 0):
                w[kind] = min(behind + self._window_ns, self._lag_ns)
        elif w and kind in w:      # on time again, or too late to be fused at all: no waiting
            del w[kind]

    def _waits_for(self, kind: str, stamp: int) -> bool:
        """A group at ``stamp`` lacking ``kind`` still waits for it: that stream shares its
        stamps with others (its last part was in a group with another kind), has not moved past
        ``stamp`` and is not silent."""
        seen = self._seen.get(kind)
        if seen is not None and (seen > stamp or not self._co.get(kind, True)):
            return False
        return not self._is_silent(kind)

    def _is_silent(self, kind: str) -> bool:
        """No part of this kind for sensor_timeout of stamp time while others came (counted
        from the last time every stream resumed after a common silence)."""
        seen = self._seen.get(kind)
        since = self._resume if seen is None else max(seen, self._resume)
        return self._newest - since > self._timeout_ns

    def _release(self, force: int | None = None) -> list[dict]:
        """Fuse the waiting groups, oldest first, while the oldest can go: complete, or every
        kind it lacks not waited for any more, or older than fusion_window (``force``: up to
        that stamp regardless)."""
        pending, out, wait = self._pending, [], self._wait
        newest = self._newest
        horizon = newest - (max(self._window_ns, *wait.values()) if wait else self._window_ns)
        while pending:
            stamp = min(pending) if len(pending) > 1 else next(iter(pending))
            parts = pending[stamp]
            if len(parts) < 3 and (force is None or stamp > force) and stamp >= horizon:
                if any(self._waits_for(k, stamp) for k in KINDS if k not in parts
                       and stamp >= newest - wait.get(k, self._window_ns)):
                    break
            del pending[stamp]
            o = self._fuse(stamp, parts)
            if o is not None:
                out.append(o)
        return out

    def flush(self) -> list[dict]:
        """Fuse every waiting group now (the end of a bag, or a live caller whose streams went
        quiet: nothing else would release the last parts)."""
        if not self._pending:
            return []
        return self._release(force=max(self._pending))

    def _fuse(self, stamp: int, parts: dict, history: bool = True) -> dict | None:
        """One event: the group of parts of one stamp (saved for re-filtering first)."""
        c = self.counters
        c["events_fused"] += 1
        partial = False
        if len(parts) == 3:
            c["samples_complete"] += 1
        else:
            missing = [k for k in KINDS if k not in parts]
            if any(self._co.get(k, False) for k in missing):
                c["incomplete_dropped"] += 1
                partial = True
        co = len(parts) > 1
        for k in parts:
            self._co[k] = co
        counted = None
        if history and self._lag_ns > 0 and not self._need_init:
            hist = self._hist
            # what this event counted, taken back if a re-filtering fuses it again
            counted = [len(parts) == 3, partial, c["partial_updates"]]
            hist.append((stamp, parts, self._save(), counted))
            if len(hist) > self.cfg.max_history:
                self._hist_floor = hist.popleft()[0]
        out = self._filter(stamp, parts)
        if counted is not None:
            counted[2] = c["partial_updates"] - counted[2]
        if self._need_init or (out is not None and out["initialized"]):
            self._hist.clear()             # nothing before an initialisation can be re-filtered
            self._hist_floor = stamp
        if out is not None:
            out["partial"] = partial
        return out

    def _save(self) -> tuple:
        """What fusing an event changes: the filter state (x, P, t, the torque low-pass, the
        Jacobian memos) and this core's (held torques, their stamp, gates, last stamp)."""
        o = self.obs
        e = o.ekf
        obs = (e._x.copy(), e._P.copy(), o.t, getattr(o, "_tau_f", None),
               *(getattr(o, a, None) for a in _MEMOS)) if hasattr(e, "_x") else None
        return (obs, self._held, (self._held_stamp, self._tau_period), self._q_ref,
                (self._last_stamp, self._last_meas), self._rejected_streak, self._since_init, self._ahead)

    def _load(self, snap: tuple) -> None:
        obs, self._held, held_at, self._q_ref, last, self._rejected_streak, self._since_init, ahead = snap
        self._held_stamp, self._tau_period = held_at
        self._last_stamp, self._last_meas = last
        self._ahead = None
        if obs is not None:
            o = self.obs
            o.ekf._x, o.ekf._P, o.t = obs[0].copy(), obs[1].copy(), obs[2]
            if hasattr(o, "_tau_f"):
                o._tau_f = obs[3]
            for a, v in zip(_MEMOS, obs[4:], strict=True):
                setattr(o, a, v)
            if ahead is not None:     # saved after a prediction ahead: back to before it
                self._restore(ahead[1])

    def _refilter(self, kind: str, stamp: int, vals: np.ndarray) -> list[dict]:
        """A late part within lag_window: back to the state saved before the first fused event
        at or after its stamp, then every event from there again, this part in its place.
        Returns the output of the newest event (the current estimate, now with the part)."""
        c, hist = self.counters, self._hist
        if hist[-1][0] < stamp:            # after the last event kept (a torque event since)
            c["late_parts"] += 1
            return []
        i = next(j for j, h in enumerate(hist) if h[0] >= stamp)
        if hist[i][0] == stamp:
            if kind in hist[i][1]:
                c["late_parts"] += 1        # that kind is fused at that stamp already
                return []
            groups = [(stamp, {**hist[i][1], kind: vals})] + [(h[0], h[1]) for h in list(hist)[i + 1:]]
        else:
            groups = [(stamp, {kind: vals})] + [(h[0], h[1]) for h in list(hist)[i:]]
        c["parts_accepted"] += 1
        c["refiltered_parts"] += 1
        seen = self._seen
        if kind not in seen or stamp > seen[kind]:   # the stream is alive (not silent) again
            seen[kind] = stamp
            self._check_silence()
        self._load(hist[i][2])
        for _ in range(len(hist) - i):       # fused again below: counted once, as fused last
            complete, partial, updates = hist.pop()[3]
            c["events_fused"] -= 1
            c["samples_complete"] -= complete
            c["incomplete_dropped"] -= partial
            c["partial_updates"] -= updates
        last = None
        for st, parts in groups:
            c["refiltered_events"] += 1
            out = self._fuse(st, parts)
            if out is not None:
                last = out
        if last is None:
            return []
        last["refiltered"] = True
        return [last]

    def _check_silence(self) -> None:
        """Streams without a part for sensor_timeout (stamp time) are silent: counted once per
        silence, listed in status()["silent_streams"]."""
        now = self._silent
        for k in KINDS:
            silent = self._is_silent(k)
            if silent and k not in now:
                now.add(k)
                self.counters["stream_silences"] += 1
            elif not silent and k in now:
                now.discard(k)

    def _torques_stale(self) -> bool:
        hs = self._held_stamp
        return self._newest is not None and (hs is None or self._newest - hs > self._torque_timeout_ns)

    def _stale_sigma_T(self, stamp: int, hs: int | None) -> np.ndarray:
        """Sigma_T of an interval predicted on stale torques, ending at ``stamp``: the held
        sample's variance (torque_stale_sigma^2 where larger) growing as a random walk since
        the held sample's stamp t_h, sigma_i^2(t) = sigma_i^2 (1 + torque_stale_growth (t - t_h)),
        i.e. a walk of intensity s_i = growth x sigma_i^2 per channel (not one s for all: the
        six-bar's T3, sigma 1 mN m on a light link, would take T1's walk).  Taken at the
        interval's midpoint: exact for the white-noise form's velocity block, linear in the
        variance (``Observer.torque_noise``).  It enters Q through M~^-1 F~ like the torque
        noise does, so the filter leans on the angles and strains during the gap and its
        covariance is honest when the torques return (docs/fusion.md)."""
        g = self.cfg.torque_stale_growth
        if g <= 0 or hs is None:
            return self._Sigma_T_stale
        last = self._last_stamp if self._last_stamp is not None else stamp
        age = max(0.5 * (last + stamp) - hs, 0) * 1e-9
        return self._Sigma_T_stale * (1.0 + g * age)

    def _time_jump(self) -> None:
        self._reset_stream()
        self.counters["time_jump_resets"] += 1
