"""Settings of the three discovery strategies (frozen dataclasses; defaults documented in
``docs/discovery.md`` with the measurements that chose them)."""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["BayesMultiSettings", "BayesSettings", "GradientSettings", "ReciprocitySettings"]


@dataclass(frozen=True)
class ReciprocitySettings:
    """Algorithm 1 (reciprocity), paper-exact.

    Attributes:
        epsilon: threshold of the region of possible locations ``{P_M >= epsilon}`` (0..1).
        area_tol: A_epsilon, cm^2: stop once the region's area is below it.
        d: minimal separation between observing locations, cm.
        sigma: the sigma of (7) in units of u, or None to use each stop's propagated
            ``sigma_u`` times ``sigma_scale`` (the noise on u is relative with the log floor
            map, so one fixed sigma cannot fit both ends of the floor).
        sigma_scale: multiplier on the stop's ``sigma_u`` when ``sigma`` is None.
        sigma_rel_floor: lower bound on sigma relative to the reading (model error), when
            ``sigma`` is None.
        max_measurements: give up after this many stops (``done`` with reason "budget").
        tie_tol: cm; candidates for z_{k+1} whose distance to z_k is within ``tie_tol`` of
            the nearest are ties, broken by ``tie_break`` (the paper leaves ties open).
        tie_break: ``"pm"``: the largest P_M (log space); ``"spread"``: the largest summed
            distance to the earlier points; ``"heading"``: the smallest turn from the car's
            heading.
        connected: the area test passes only when ``{P_M >= epsilon}`` is one connected
            piece (8-connected); two pieces are two possible locations (two level sets
            crossing twice), so another measurement is taken (False: the area alone, as the
            paper's test reads).
    """

    epsilon: float = 0.8
    area_tol: float = 25.0
    d: float = 15.0
    sigma: float | None = None
    sigma_scale: float = 1.0
    sigma_rel_floor: float = 0.1
    max_measurements: int = 30
    tie_tol: float = 1.5
    tie_break: str = "pm"
    connected: bool = True


@dataclass(frozen=True)
class GradientSettings:
    """Algorithm 2 (gradient ascent with bang-bang steering), paper-exact.

    Attributes:
        i_min: weakest signal at which the gradient is measured, units of u; None:
            ``i_min_fraction * u_saturation``.
        i_min_fraction: see ``i_min``.
        i_max: stop once a stop's reading reaches it; None: ``u_saturation`` (a saturated
            reading also stops), or ``i_max_fallback * strength`` without saturation.
        i_max_fallback: see ``i_max``.
        d: separation of the exploration stops while the signal is weak, cm.
        probe: arc length of each of the two gradient probes, cm (reverse, then forward to
            the side at full lock).
        step: arc length of one bang-bang step, cm (``step_mode = "fixed"``).
        max_stops: give up after this many stops.
        probe_side: arc length of the side probe z_{k,3}, cm; None: ``probe`` (the paper's
            "a little": then z_{k,3} ends 1.2 cm beside z_{k,1} and the plane's cross-track
            slope rests on that baseline).
        step_mode: ``"fixed"`` (every step ``step`` cm) or ``"scaled"`` (see
            ``Gradient.step_length``: ``step_gain`` times the free-space distance
            ``c / (2 pi |grad u|)``, within [``step_min``, ``step_max``]).
        step_gain, step_min, step_max: see ``step_mode``.
        stop_at_any_stop: the I_max test on every stop, the probes' too (False: on the
            z_{k,1} only, as the pseudo-code reads).
        gradient_mode: ``"plane"`` (the paper: the plane through the three readings of the
            cycle) or ``"fit"`` (not in the paper: the gradient at z_{k,3} of the field
            ``c G(., s)`` of the source point s that best fits every stop's ADC reading so
            far, see ``Gradient.fit_source``; the step is then the distance to s, within
            [``step_min``, ``step_max``]). Needs the problem's ``adc_model``; without it, or
            before ``fit_min_stops`` readings of at least I_min, the plane.
        refine: once the I_max test fires, report the best-fitting source point within
            ``refine_radius`` cm of the final stop instead of the stop itself (not in the
            paper: the readings saturate within ~6 cm of the source, so the stop alone lands
            anywhere in that disk). Needs the problem's ``adc_model``.
        refine_radius: see ``refine``, cm.
        refine_stops: with ``refine``, up to this many extra stops while the source
            points that fit nearly as well spread more than ``refine_spread`` cm, each where
            their predicted readings differ most (``Gradient._refine``), the fit repeated
            after each.
        refine_spread: see ``refine_stops``, cm (rms).
        fit_min_stops: readings of at least I_min (or saturated) before ``gradient_mode =
            "fit"`` takes over from the plane.
        fit_model_error: relative model error of u in the fit (the model's grid, the
            floor's gray quantization), added in quadrature to the stop's ADC noise through
            the sensor curve's slope d ADC / d ln u.
    """

    i_min: float | None = None
    i_min_fraction: float = 0.01
    i_max: float | None = None
    i_max_fallback: float = 1.0
    d: float = 15.0
    probe: float = 6.0
    step: float = 8.0
    max_stops: int = 120
    probe_side: float | None = None
    step_mode: str = "fixed"
    step_gain: float = 0.7
    step_min: float = 4.0
    step_max: float = 30.0
    stop_at_any_stop: bool = False
    gradient_mode: str = "plane"
    refine: bool = False
    refine_radius: float = 10.0
    refine_stops: int = 0
    refine_spread: float = 1.5
    fit_min_stops: int = 3
    fit_model_error: float = 0.03

    @classmethod
    def preset(cls, name: str) -> GradientSettings:
        """A named preset (``docs/discovery.md``, "Algorithm 2"):

        * ``"paper"``: Algorithm 2 as the paper's pseudo-code reads (the defaults): 6 cm
          probes, 8 cm bang-bang steps, the I_max test on the z_{k,1} only;
        * ``"fast"``: a 12 cm side probe, steps of 0.7 times the free-space distance
          ``c / (2 pi |grad u|)`` within 4-30 cm, the I_max test on every stop (2-3x fewer
          stops; on the paper-like arena from the paper's start more accurate too, on the
          other scorecard arenas not: the measurements are in docs/discovery.md);
        * ``"fit"``: ``"fast"`` with the known signal model fitted to the stops' ADC readings
          (not in the paper): the steps go up the fitted field's gradient
          (``gradient_mode = "fit"``), and once the I_max test fires the estimate is the
          best fit near that stop, with at most one extra stop where the plausible fits
          disagree most (``refine``, ``refine_stops = 1``). Needs the problem's
          ``adc_model``; without one it is ``"fast"``.
        """
        if name == "paper":
            return cls()
        if name == "fast":
            return cls(probe_side=12.0, step_mode="scaled", stop_at_any_stop=True)
        if name == "fit":
            return cls(probe_side=12.0, step_mode="scaled", stop_at_any_stop=True,
                       gradient_mode="fit", refine=True, refine_stops=1)
        raise ValueError(f"no gradient preset {name!r}: choose paper, fast or fit")


@dataclass(frozen=True)
class BayesSettings:
    """Our Bayesian, information-driven mode.

    Attributes:
        strength_range: (lo, hi) prior range of c relative to the problem's ``strength``
            (log-uniform prior).
        n_strength: number of log-spaced strength values on that range.
        model_error: relative model error added in quadrature to each sample's sigma_u.
        censor_gray_hi: readings at or above the level this many print levels below the
            saturation level are right-censored there (see ``bayes``).
        censor_gray_lo: readings at or below the level this many print levels above the
            darkest print are left-censored there.
        print_levels: gray levels between ``u_floor`` and ``u_saturation`` on the printed
            floor (their quantization is a model error); None to ignore it.
        bin_cm: consecutive uncensored samples within this distance are merged into one
            measurement (their sensor noise averages, the model errors do not).
        model_error_log: a further relative model error of ``model_error_log *
            ln(u_saturation / u)`` (grows with the distance from the source).
        area_tol: A_epsilon, cm^2: stop when the ``credible`` region is smaller; None:
            30 cm^2 when the problem has an ``adc_model`` (readings near the source are then
            weighed, not censored, and the region is honest at that size), else 16 cm^2
            (harness sweeps, ``docs/discovery.md``).
        credible: mass of the highest-posterior-density region (0.95).
        candidate_spacing: spacing of the candidate measurement points, cm.
        stop_time_s: time charged for a stop's measurement, s (added to the travel time).
        n_hypotheses: systematic draws from the posterior (duplicates merged) that stand
            for it in the expected information gain of a leg.
        check_every: evaluate the stopping rule every this many samples (mid-leg).
        check_every_near: ... every this many samples once the last evaluated region was
            smaller than ``near_factor * area_tol`` (the check is costly: it is worth
            running often only when it may end the search; docs/discovery.md).
        near_factor: see ``check_every_near``.
        max_stops: give up after this many stops.
        min_target_distance: cm; candidates closer than this to the car are not targets.
        sample_lattice: cm; Green's function rows G(z, .) for samples are computed at the
            nodes of a lattice of this spacing and interpolated bilinearly in z (None: the
            grid itself, exact but one solve per new node).
        row_cache: how many lattice rows to keep (LRU).
        tau_guess: relative noise of one sample assumed before any sample was seen.
        stop_samples: samples averaged at a stop, for the information gain of a stop.
        rerank: how many best candidates ``problem.travel_time`` re-ranks.
        estimate_radius: cm; the estimate is the posterior mean within this radius of the
            most probable node.
        time_exponent: the utility is information gain / time**time_exponent (1: per second;
            larger values prefer short legs).
        refine: refine the estimate below the grid (see ``Bayes.refine``; about 100 solves,
            once per ``estimate()``).
        leg_samples: the information of a leg counts the samples taken on the way, jointly
            with the stop at its end (False: the stop alone).
        sample_rate_hz: samples per second while driving (the firmware's 30 Hz), for the
            information of a leg.
        first_stop: measure at the start before the first decision when no sample has been
            observed yet (the prior alone cannot tell where to go).
        confirm_cm: cm; the search ends mid-leg only once some sample (on a leg or at a
            stop) has come within this distance of the point estimate; until then the leg
            goes on to its stop (0: off, the default: the rule costs one stop more in 9 of
            10 scorecard missions for a better worst case; ``station.toml`` ``[discovery]
            bayes_confirm = 6`` turns it on; docs/discovery.md).
        confirm_stops: the same rule at a stop, too: a small region around a spot no
            sample came within ``confirm_cm`` of sends the car to the candidate nearest to
            it first (more stops and travel; docs/discovery.md).
        strength_rel_sd: the search ends mid-leg only while the posterior sd of the
            strength is at most this times its mean; else the leg goes on to its stop,
            where the region decides as before (the flat top's position-strength
            ambiguity; 0: off; docs/discovery.md).
    """

    strength_range: tuple[float, float] = (0.25, 4.0)
    n_strength: int = 32
    model_error: float = 0.03
    model_error_log: float = 0.04
    censor_gray_hi: float = 30.0
    censor_gray_lo: float = 5.0
    print_levels: float | None = 183.0
    bin_cm: float = 2.0
    area_tol: float | None = None
    credible: float = 0.95
    candidate_spacing: float = 8.0
    stop_time_s: float = 2.0
    n_hypotheses: int = 150
    check_every: int = 30
    check_every_near: int = 10
    near_factor: float = 3.0
    max_stops: int = 12
    min_target_distance: float = 8.0
    sample_lattice: float | None = 2.0
    row_cache: int = 1500
    tau_guess: float = 0.08
    stop_samples: int = 15
    rerank: int = 5
    estimate_radius: float = 4.0
    first_stop: bool = True
    refine: bool = True
    time_exponent: float = 1.0
    leg_samples: bool = True
    sample_rate_hz: float = 30.0
    confirm_cm: float = 0.0
    confirm_stops: bool = False
    strength_rel_sd: float = 0.3


@dataclass(frozen=True)
class BayesMultiSettings:
    """The Bayesian mode over an unknown number of sources K = 1..``k_max`` (``bayes-multi``).

    Attributes:
        base: the single-source mode's settings it shares (noise model, censoring, bins,
            candidates, travel time, ``n_hypotheses``, ``max_stops``, ``first_stop``). The
            single-source posterior runs beside the multi-source one on the same samples,
            with these settings: when K = 1 is the most probable, its estimate and its 95 %
            region (the single-source mode's, today's accuracy) answer.
        k_max: largest number of sources (1..3).
        cell_cm: spacing of the position cells of the hypotheses, cm (pairs and triples of
            cells; the estimate is then refined on the grid's nodes).
        min_separation: cm; two sources of one hypothesis are at least this far apart
            (closer pairs cannot be told from one source and count as K - 1).
        triple_cells: K = 3 hypotheses are the triples of this many best cells (by their
            marginal posterior under K = 1 and 2).
        k_confidence: stop once the posterior of the most probable K reaches it ...
        spread_cm: ... and every source's position posterior (given that K) has an rms
            radius below this, cm (the cell's own spread included).
        min_stops: take at least this many stops before stopping (two sources near each
            other look like one from far away).
        lin_adc_sd: an ADC bin enters the linear first stage (its mean ADC inverted through
            the curve) when its sd in ln u is below this; flat-top bins only the exact stages.
        newton_iters: Newton iterations of each hypothesis' strengths (exact stages).
        stage_two: per K, how many best hypotheses of the linear stage the exact likelihood
            scores (K = 1: every cell).
        fine_mass: the cell tuples holding this share of each K's mass are split into the
            nodes of their footprints (stage three) ...
        fine_tuples: ... at most this many per K ...
        fine_cm: ... on sites this far apart, cm (each standing for its share of the cell).
        polish_window: the best hypothesis of each K is polished on the grid's nodes by
            coordinate descent, this many nodes each side of each source (its estimate).
        strength_var: variance of ln c added to the model error of the readings the
            hypotheses predict (decisions).
        k_penalty: the prior on K, nats: ``ln P(K) = -k_penalty (K - 1)`` + const (each
            source beyond the first must pay for itself beyond its Occam factor: the model's
            small misfits are not explained by phantom weak sources).
        k_floor: the decisions' hypotheses raise each K next to the most probable one to
            this mass before the draws are normalized (with both K - 1 and K + 1 raised,
            each holds floor / (1 + 2 floor)), half of it on its best fit: the legs test
            K +- 1 too.
        max_ratio: the sources of one hypothesis have strengths within 1:max_ratio (a
            much weaker one where nothing was measured is the same hypothesis as K - 1).
        confirm_cm: before stopping, some sample (on a leg or at a stop) must have come
            within this of each estimated source; else the car goes to the candidate nearest
            to it (0: off).
        confirm_stops: (unused by this mode; the single-source setting's counterpart).
        local_cm: every pair of cells within this of the K = 1 estimate goes to the exact
            stage beside the linear stage's best pairs, cm (0: off): near two sources 15-30
            cm apart the readings are on the flat top, which the linear stage leaves out.
        rivals: at most this many rival pairs: pairs within ``local_cm`` of the K = 1
            estimate, ``rival_sep`` apart, strengths within 1:``max_ratio``, other than the
            best pair, whose log-likelihood (maximized, no Occam factor) is within
            ``rival_nats`` of the best of K = 1 and K = 2 (0: off). While one is left the
            mode does not stop with K <= 2, and the decisions' hypotheses carry them with
            ``rival_share`` of the weight (instead of the K = 2 floor when K = 1 leads), so
            the legs go where they and the estimate differ.
        rival_sep: cm, see ``rivals``.
        rival_nats: see ``rivals``.
        rival_share: see ``rivals``.
    """

    base: BayesSettings = BayesSettings()
    k_max: int = 3
    cell_cm: float = 4.0
    min_separation: float = 12.0
    triple_cells: int = 40
    k_confidence: float = 0.99
    spread_cm: float = 3.5
    min_stops: int = 4
    lin_adc_sd: float = 0.5
    newton_iters: int = 8
    stage_two: tuple[int, int, int] = (0, 3000, 1000)
    fine_mass: float = 0.999
    fine_tuples: tuple[int, int, int] = (30, 30, 3)
    fine_cm: float = 2.0
    polish_window: int = 2
    strength_var: float = 0.0025
    k_penalty: float = 1.5
    k_floor: float = 0.25
    max_ratio: float = 4.0
    confirm_cm: float = 6.0
    confirm_stops: bool = False
    local_cm: float = 20.0
    rivals: int = 4
    rival_sep: float = 15.0
    rival_nats: float = 1.0
    rival_share: float = 0.3
