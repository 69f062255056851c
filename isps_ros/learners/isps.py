"""``isps``: the product's learner -- the paper's memory search made pessimistic, self-calibrating and global.

The paper's method (``ours``, :mod:`isps_ros.learners.ours`) maximises U_hat over the
region where the ESS reaches a fixed threshold.  Maximising a noisy estimate picks the
theta where a few lucky trials dominate (the winner's curse): on acrobot, with an ESS of
2 out of hundreds of 400-step trials, the proposals' U_hat exceeded the realised return
at 243 of 245 proposals.  And an importance-sampled estimate sees nothing beyond the
data's support, so where every trial fails alike (cartpole's early pool policies) the
search has no direction.  ``isps`` keeps what makes the method trial-efficient -- every
past trial in memory, the mixture importance weights, the (centred) matrix baseline, the
candidate list of all past policies, the Armijo ascent, no trial spent on the search --
and changes three things:

1. **A lower confidence bound as the objective.**  The search maximises

       LCB(theta) = U_hat(theta) - lcb_lambda * se(theta)

   with ``se`` the standard error of :attr:`isps_ros.estimators.Estimate.se`: the larger
   of the delta-method standard error of the weighted estimate and s(theta)/sqrt(ESS),
   s(theta) the per-trial return noise at theta from within-policy deviations (a few
   agreeing lucky trials cannot make it small).  ``s / sqrt(ESS)`` depends on theta through
   the ESS, i.e. the Renyi-2 divergence between pi_theta and the mixture of past policies
   (ESS ~= N / exp(D_2)): the POIS bound (Metelli et al. 2018) with the return's noise in
   place of its range.  LCB moves with the rewards as U does (shift- and scale-equivariant).
   Once the run has *improved* on its first policy (3. below), ``se`` is the standard
   error of the per-decision estimate instead (``se_form_improved`` "per_decision"; prefix
   weights and the per-decision ESS, :attr:`~isps_ros.estimators.Estimate.se`): tighter,
   so the local step keeps refining near an optimum where the trajectory standard error
   would stall it (LQR).  Before that it is the trajectory one (``se_form``): the larger
   standard error of a failing start is what sends its stalled local steps to the GP step
   that finds the good region (cartpole; docs/results.md, session 10).

2. **A trust region that calibrates itself** (:class:`PessimisticSearch`).  Each ascent
   may move at most ``radius`` nats of trajectory KL divergence from its start, estimated
   on the start policy's own trials (the policy's own metric: one radius serves gains of
   size 1 and of size 200), on top of the ESS floor ``ess_threshold``.  The ascent steps
   along the natural gradient F^-1 g (F the trajectory Fisher information at the start,
   from the start's trials; g the finite-difference gradient of the bound), and its first
   trial step lands on the quadratic model's KL boundary, a^2 g^T F^-1 g / 2 = radius; the
   Armijo search backtracks from there (at most ``max_backtracks`` = 5 halvings).  An
   ascent ends once an accepted step reaches ``tr_boundary`` (a quarter) of the radius:
   one trust-region step per batch, as in classic trust-region methods and TRPO (Schulman
   et al. 2015), which is also what makes a search call cheaper than ``ours``'s.  After each batch
   the realised mean return R_bar of the trials just run is compared with the U_hat that
   chose them, in standard errors of R_bar: z = (R_bar - U_hat) / se(R_bar).
   z < -``tr_z`` (the model was trusted too far): the radius shrinks by ``tr_factor``;
   z > -1 with the proposal on the region's boundary (its KL at least ``tr_boundary`` of
   the radius; the prediction held): it grows, by ``tr_factor`` or, where that proposal was
   refining (``gp_refine``, below), by ``tr_refine_factor`` (4: session 26).
   This is the ratio test of classic trust-region methods (Nocedal and Wright, Alg. 4.1)
   made noise-aware: with 10 trials per batch the plain ratio of actual to predicted
   improvement is mostly noise.

3. **A global step where the local one is exhausted.**  When the local step's lower bound
   gains less than ``explore_below`` standard errors over its start, the proposal is the
   maximiser of expected improvement under a Gaussian process over the past policies'
   mean returns (:mod:`isps_ros.surrogate`; a kernel over policies as in Wilson, Fern and
   Tadepalli, JMLR 2014), searched in a box around the GP's best past policy (its
   posterior mean capped at the policy's own mean + ``tr_z`` standard errors,
   :func:`incumbent_index`: a GP that smooths over a bad batch cannot centre the box on
   it) whose side
   (``gp_region``, a fraction of the box :func:`~isps_ros.surrogate.search_box`) doubles
   after a step that beat the best mean so far and halves after two that did not
   (TuRBO, Eriksson et al. 2019).  TuRBO's rule is for noise-free objectives; once the
   run has improved (below), a beat must be significant, ``gp_grow_z`` (2) standard
   errors, to grow the region, and a beat within the noise neither grows nor shrinks it:
   near LQR's optimum, beats of a few thousandths in a batch of standard error 0.02 used
   to double the region three times in a row, until a step reached an unstable gain.
   Before the run has improved, any beat grows it: from a failing start (cartpole) broad
   exploration is what finds the first good region.  Where TuRBO would restart, when the
   region is at its smallest (``gp_region_min``) and two more steps fail to beat the best,
   the next global step whose incumbent has only one batch re-runs the incumbent instead
   (``gp_replicate``; replication, as noisy Bayesian optimisation does): the best mean of
   10 trials is an upward-biased pick, and on acrobot it is often a batch of 10 balanced
   trials (s.e. 0.1-1) among neighbours that fall in some of theirs, around which the
   smallest region would explore for the rest of the run.  A re-run neither grows nor
   shrinks the region, nor counts towards ``explore_harm``.  Every trial of such a step joins the
   memory and the importance-sampled search like any other.  Once the run has *improved* -- its best
   policy's mean return beats its first policy's by ``tr_z`` standard errors and by
   ``improve_fraction`` (5%) of the way from the first policy's mean to the return's upper
   bound (:attr:`~isps_ros.testbeds.base.Testbed.return_upper_bound`, 0 for the paper's
   testbeds; where none is known, significance alone) -- a global
   step also needs an expected improvement of at least ``explore_ei`` (0.01) standard
   errors of U_hat; before that it needs only a positive one.  This is how the learner
   tells "flat and failing" (cartpole's failing pool policies: every trial fails alike,
   the GP is flat, and only exploring finds the good region) from "flat and good" (near
   LQR's optimum the GP's expected improvement is 1e-11..1e-54 return units, and a GP
   step there only spends a batch on a worse policy).  An expected improvement of exactly
   zero in floating point (the best mean lies more than about 38 posterior standard
   deviations above the GP's mean everywhere in the region: mountain car's batches of
   identical -200s around a rare success) means the GP has nothing to explore, and the
   local step, whose importance weights do see the rare successes, is taken instead.
   No more global steps are taken once ``explore_harm`` (2) of them, after the run has
   improved (``explore_harm_improved``), realised a mean below the first policy's by more
   than ``tr_z`` standard errors and by ``explore_harm_fraction`` (10%) of the first mean's
   distance to the return's upper bound (session 29): exploration that has twice made the
   robot materially worse than where it started stops, and the run refines locally.  The
   stop counted from the start and by significance alone up to session 8, and was off in
   sessions 8-28: on cartpole, whose starts' batches have standard errors of 2-9, small
   deficits count as significant, and two exploratory batches 17 and 20 below a failing
   start of -346.6 ended for good the exploration that finds the good region; that start
   has not improved, and 20 is 6% of its distance to 0 (docs/results.md).  Why
   ``improve_fraction``: a cartpole policy whose pole falls at step 20 scores about -380,
   and batches that fall a few steps later beat it by 4 at 2 standard errors.  With
   significance alone that counted as improved, and switched on the gate (and the tighter
   standard error) while every trial still failed; the GP step, whose expected
   improvement on such a plateau is about 1e-11, was then refused for the rest of the run
   (docs/results.md, session 11).

Two rules keep the global step from making a run worse than its start (session 12).  Where
the smallest region would replicate but the run has not improved on its first policy, the
region re-opens to its largest (``gp_restart_unimproved``; TuRBO's restart): an acrobot run
still at its start otherwise spent its last 30-49 batches on perturbations of a policy
around which nothing better had been found, and ended below it on average.  And the global
step searches only the *safe set* (``gp_safe_fraction``; SafeOpt, Sui et al. 2015, as in
safe controller tuning on robots, Berkenkamp et al. 2016): the thetas where the GP's lower
bound, mean - ``tr_z`` sd, is at least the GP's mean at the first policy minus
``gp_safe_fraction`` (a half) of that mean's distance to the return's upper bound
(``gp_safe_reference`` "mean", session 19).  A good start (acrobot's -80) thus explores only
where the GP's lower bound is at least -120, while a failing one (cartpole's -380) has a floor
near -570, which bounds little.  Until session 18 the floor was measured from the GP's lower
bound at the first policy instead (``gp_safe_reference`` "lower_bound"), so a start the GP knew
poorly lowered it: an acrobot first batch with one fall in 10 has a standard error of about 77,
and the floor of such a start sat some 150 further down.  The first policy itself is in the
safe set once the GP knows it within the margin; the step searches random points of the
region around the incumbent, so it can find none.  Where no
upper bound is known (``gym:<id>``) there is no safe set; where nothing in the region is safe,
the local step is taken (diagnostic ``gp_safe_empty``), and a pending replication waits for
the next global step.

A run that has improved but whose best is still poor escapes the region (``gp_escape``,
session 17): where the gate refuses the region's global step, the whole box's safe set is
searched as well, and its step is taken if it passes the gate -- but only while the best past
mean lies in the bottom ``gp_escape_below`` (three quarters) of the return's range, from the
worst return (``step_reward_lower_bound`` times the horizon) to the upper bound.  Cartpole's
runs that balance the pole with the cart far from the target (about -180 of [-400, 0]) used to
refine that plateau to the end while box-wide Bayesian optimisation found the better region;
a good run (acrobot's best batches near 0, LQR with no known bound) never escapes, so the
escape cannot send it to the box's unstable or falling policies (diagnostic ``gp_escape``).
The gate alone does not free every such run: on its plateau the smallest region's steps keep an
expected improvement of a few return units, pass the gate and realise nothing (cartpole policy 8
seed 1: 22 of its last 25 proposals).  With ``gp_escape_compare`` "smallest" (session 30) the whole
box is searched as well while the region is at its smallest side, and its step is taken where it
expects the larger improvement.

A run that has improved and whose best is good only refines (``gp_refine``, session 25): where the
escape is not allowed (the best past mean above the bottom three quarters of the range, or no bound
known), the run has improved on its first policy, and the trust region is at least as large as it
started (``tr_radius``: it has grown after predictions that held at least as often as it shrank after
ones that failed), every proposal is the local step.  The EI gate measures the GP's expected improvement in standard errors of
U_hat, and with the state-value control variate (below) that standard error fell 10-20 times near LQR's
optimum, so GP steps with an EI of 1e-4..0.4 return units passed it; the GP, fitted over means from
-250 to -0.13, still sees a large upside there and its steps realised worse than the local ones (LQR
iterations 16-20: -0.154 against -0.133, closed form).  Without them LQR's gap at 200 trials fell from
9.2% to 2.0%.  The radius condition keeps acrobot's GP steps: there the local predictions fail (a lucky
batch near 0 among falling ones; the radius shrinks to 0.5-0.125) while the GP's steps around the
incumbent carry the run, and refining without it cost acrobot 10.0 +- 5.6 over 60 runs
(docs/results.md, session 25).  While a run refines, a prediction that held grows the radius by
``tr_refine_factor`` (4) instead of ``tr_factor`` (2): the local step is then the only step, and where
its predictions keep holding (LQR) it reaches the optimum in fewer batches, while where they fail
(acrobot's falls) the radius shrinks by ``tr_factor`` as before, and refining stops once it is below
``tr_radius`` (session 26, seeds 0-5: LQR's gap at 200 trials 1.76% -> 1.19% over seeds 0-3, cartpole
+0.9 +- 1.1, acrobot +7.1 +- 3.7 over seeds 2-5 and +13.8 +- 7.1 over seeds 0-1, the same runs below
their start; docs/results.md).

A model-free guard keeps a good start from being left worse (``guard``, on since session 20): the GP and the
importance weights both miss the falls that make acrobot's good starts worse (the GP steps' optimism,
the missing mass below), but the realised returns do not.  Where the first policy is good (its mean in
the top quarter of the return's range, ``guard_above``; never where no bound is known), the guard
pools the trials of the last ``guard_window`` (5) steps, local or global, and compares their mean with
that of every trial at the first policy's theta: ``tr_z`` standard errors below is a *strike*, and
after the k-th strike the next min(2^(k-1), ``guard_max_wait``) batches run the first policy again
(an exponential back-off); a full window that is not below takes one strike back.  Those re-runs
also measure the reference: a first batch of 10 balancing trials is an upward-biased pick, and each
re-run pools more of the start's trials into the mean the steps are judged by.  They are neither
trust-region nor GP-region steps, and they are not judged (diagnostics ``guard_fallback``,
``guard_strikes``, ``guard_wait``; :meth:`restore` takes the strikes and the wait back on resume, and
the window refills).  An option, off (``guard_confirm``, session 21): before the first step, a first
batch that might be good (its mean plus ``tr_z`` standard errors in the top quarter) is confirmed by
more batches of the first policy, so that whether the guard applies, and its reference, rest on more
than one batch.  With one more batch, acrobot lost 11.7 ± 9.2 at 500 trials and 4 of 80 runs ended
below their start instead of 3.  Another, off (``guard_best``, session 27): once a run has improved, judge
the window by the best policy first run before it (the theta with the best mean among those, none of the
window's), and re-run that one after a strike.  It stops cartpole's late GP steps from leaving a plateau
run far below its best, and it also stops the exploration below the plateau that finds the good region:
cartpole lost 16.0 ± 8.9 at 500 trials over seeds 0-3 (docs/results.md).

Four more options, off (session 28, docs/results.md): ``gp_restart_poor`` (TuRBO's restart also for an
improved run whose best is still low in the return's range), ``clip_sum_to_hull`` (the whole estimate, the
control variate's term included, clipped to the step rewards' range), ``gp_clip_to_bound`` (the GP step's
expected improvement that of min(f, U_max), its prediction capped at U_max) and ``objective_coverage`` (the
local search bounds U_cov, :meth:`TrustRegionISPSLearner.covered_bound`, instead of U_hat).  The last brings
acrobot's optimism within a batch's standard error and costs cartpole, whose good steps also leave the data.
``coverage_fill`` "last" (session 29) counts the uncovered share at the last policy's mean return instead of
R_worst; the shrunk gains hand the proposals to the GP step and cost LQR and cartpole.

The estimate carries a state-value control variate (``state_baseline``, on since session 24; ``ours``
keeps the paper's estimate): a fitted V_t(s_t) subtracted from the per-decision estimate with the
regression coefficient at the policy run last, where that removes at least half of the estimate's
variance (:func:`isps_ros.estimators.control_variate_coefficient`).  Near LQR's optimum the return's
noise is the state's, the standard error falls 10-20 times, and the lower bound can follow sigma down;
on cartpole and mountain car the fit removes less than half and U_hat is the paper's.

The final policy (:meth:`recommend`, what the run hands over) is never a global step: it
is the local search's best lower bound, or with ``recommend_coverage`` (off) the best of that
answer and the past policies by a bound that also counts the trajectories the memory does not
cover (:meth:`TrustRegionISPSLearner.covered_bound`).  The self-normalised estimate spreads a
policy's whole probability over the trials in memory, and the trials whose weight vanishes away
from the policies that ran them are the long excursions from equilibrium -- the falls: on
acrobot, within one past policy, a falling trial's log weight at the final policy lies thousands
of nats below a balancing one's (``bench/isps_missing_mass.py``), so U_hat is about 0 even at
final policies whose fresh mean is -250 (docs/results.md, session 16).  The trust region's state
is in every proposal's diagnostics, hence in the progress messages of a bag; :meth:`restore`
takes it back on resume.  The global step's random numbers come from ``np.random.default_rng([seed, J])``
(J = policies in memory), so given the memory and that state a proposal is deterministic.

This module never imports rclpy.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import linalg, special

from isps_ros.estimators import Estimate, ReturnEstimator, log_ess, moderated_variances
from isps_ros.learners.base import Learner, Proposal
from isps_ros.policies import Policy
from isps_ros.surrogate import PolicyGP, search_box
from isps_ros.search import ESSSearch, SearchConfig
from isps_ros.testbeds import return_upper_bound, step_reward_lower_bound
from isps_ros.trial import TrialMemory


@dataclass
class ISPSConfig(SearchConfig):
    """Configuration of ``isps``: the search of ``ours`` plus the LCB objective, the KL trust region and the GP step."""

    #: ESS every proposal must reach (a floor for the estimate's validity; the trust region is the KL ball)
    ess_threshold: float = 2.0
    #: the state-value control variate, with its regression coefficient where it removes at least half
    #: of the estimate's variance (EstimatorConfig.state_baseline; docs/results.md, session 24)
    state_baseline: bool = True
    #: Armijo halvings per line search (the first trial step is on the trust region's boundary)
    max_backtracks: int = 5
    #: pessimism: the objective is U_hat - lcb_lambda * se(theta) (Estimate.se, a standard error of U_hat)
    lcb_lambda: float = 1.0
    #: which standard error se(theta) is until the run has improved on its first policy (see improved):
    #: "trajectory" (from the whole-trajectory weights and their ESS) or "per_decision" (that of the
    #: per-decision estimate: prefix weights and the per-decision ESS; Estimate.se)
    se_form: str = "trajectory"
    #: ... and once it has improved
    se_form_improved: str = "per_decision"
    #: initial trust-region radius: trajectory KL divergence from the ascent's start, in nats
    tr_radius: float = 1.0
    #: smallest trust-region radius (nats)
    tr_min_radius: float = 0.01
    #: largest trust-region radius (nats)
    tr_max_radius: float = 100.0
    #: factor by which the radius shrinks or grows
    tr_factor: float = 2.0
    #: factor by which the radius grows after a refining proposal (gp_refine) whose prediction held: a run that
    #: only refines takes its local steps as far as its predictions keep holding (session 26)
    tr_refine_factor: float = 4.0
    #: shrink when the realised mean is this many standard errors below the prediction
    tr_z: float = 2.0
    #: take a global step (GP expected improvement) when the local step's LCB gain is below this many standard errors
    explore_below: float = 1.0
    #: ... and, once the run has improved on its first policy (explore_gate), only when the GP's expected
    #: improvement there is at least this many standard errors (0: no gate)
    explore_ei: float = 0.01
    #: when the explore_ei gate applies: "improved" (once the best policy's mean beats the first policy's by
    #: tr_z standard errors and by improve_fraction of the way to the return's bound; before that, every stalled local step is replaced by a GP step whose expected
    #: improvement is above zero) or "always"
    explore_gate: str = "improved"
    #: "improved" also needs the best mean to have closed this fraction of the gap from the first policy's
    #: mean to the testbed's upper bound on the return (Testbed.return_upper_bound; 0 for the paper's
    #: testbeds), so that a failing start's gain of a few return units is not an improvement (0: no such
    #: requirement; none either where no bound is known)
    improve_fraction: float = 0.05
    #: "improved" compares the *best* of the J - 1 later policies with the first, so its z accounts for that
    #: pick (Bonferroni): z = Phi^-1(1 - Phi(-tr_z) / (J - 1)) instead of tr_z (2.84 at J = 11, 3.31 at J = 50)
    improve_multiplicity: bool = False
    #: "improved" takes the first policy as the mean of every trial at its theta and does not count its
    #: re-runs (the guard's, a replication) as later policies; off, the first batch is the first policy and
    #: every later batch a later one (measured in session 21 and not adopted: docs/results.md)
    improve_pooled_start: bool = False
    #: stop taking global steps once this many of them realised a mean significantly (tr_z standard
    #: errors) below the first policy's (0: never stop, sessions 8-28: counted from the start and by significance
    #: alone, it kept failing cartpole starts failing; 2 since session 29, with the next two fields)
    explore_harm: int = 2
    #: a global step counts towards explore_harm only where its deficit to the first policy's mean is also at
    #: least this fraction of that mean's distance to the return's upper bound (as improve_fraction; ignored where
    #: no bound is known; 0: significance alone; session 29)
    explore_harm_fraction: float = 0.1
    #: a global step counts towards explore_harm only once the run has improved on its first policy (session 29)
    explore_harm_improved: bool = True
    #: the global step's box: the testbed's pool box widened this many times (see isps_ros.surrogate.search_box)
    box_scale: float = 2.0
    #: once the run has improved (explore_gate), the global step's region grows only after a step whose mean beat
    #: the best mean before it by this many standard errors (a beat within the noise neither grows nor shrinks
    #: it); before that, any beat grows it (0: always any beat, TuRBO's noise-free rule)
    gp_grow_z: float = 2.0
    #: initial side of the global step's own trust region (TuRBO): a box around the incumbent, as a fraction of the box
    gp_region: float = 0.1
    #: smallest side of that region (fraction of the box)
    gp_region_min: float = 0.025
    #: largest side of that region (fraction of the box)
    gp_region_max: float = 1.0
    #: once the region is at its smallest and two more global steps fail to beat the best, the next global
    #: step whose incumbent (the region's centre) has only one batch runs that policy again (noisy BO's
    #: replication: a lucky batch must be measured again before the search stays centred on it)
    gp_replicate: bool = True
    #: a run that has not improved on its first policy re-opens the region to gp_region_max once the smallest
    #: region has failed twice more (where it would otherwise replicate: TuRBO's restart)
    gp_restart_unimproved: bool = True
    #: ... and so does a run that has improved but whose best is still poor (escape_allowed: the best past mean in the
    #: bottom gp_escape_below of the return's range), where it would otherwise replicate (session 28)
    gp_restart_poor: bool = False
    #: the global step searches only the safe set, where the GP's lower bound mean - tr_z sd is at least
    #: the GP's mean at the first policy (gp_safe_reference) minus this fraction of its distance to the return's
    #: upper bound (SafeOpt; 0: no safe set, nor where no bound is known)
    gp_safe_fraction: float = 0.5
    #: what the safe set's floor is measured from at the first policy: "mean" (the GP's mean there; session 19) or
    #: "lower_bound" (the GP's mean - tr_z sd there, sessions 12-18, under which a start the GP knows poorly
    #: lowered the floor); with "mean" the first policy itself is outside the safe set until the GP knows it
    #: within the margin
    gp_safe_reference: str = "mean"
    #: where the EI gate refuses the region's global step, search the whole box (its safe set) as well, and take
    #: that step if it passes the gate (a run stuck on a plateau after a small improvement: cartpole), while
    #: gp_escape_below allows it
    gp_escape: bool = True
    #: ... only while the best past policy's mean lies below R_worst + gp_escape_below (U_max - R_worst), the
    #: return's range from the testbed's bounds (step_reward_lower_bound times the horizon, return_upper_bound):
    #: a run whose best is still in the bottom of the range keeps searching the whole box, one whose best is
    #: good refines it (1: at any best, also where no bound is known; below 1 no escape where none is known)
    gp_escape_below: float = 0.75
    #: where gp_escape_below allows the escape, search the whole box's safe set also where the gate passes the
    #: region's step, and take the whole box's step where its expected improvement is the larger: "never" (only
    #: where the gate refuses), "smallest" (while the region is at gp_region_min: a run on a plateau whose
    #: smallest region keeps passing the gate, cartpole; session 30) or "always" (with gp_escape_plugin the two
    #: expected improvements have different incumbents)
    gp_escape_compare: str = "smallest"
    #: once the run has improved on its first policy (see improved) and its best is good -- where gp_escape_below
    #: no longer lets the escape search the whole box: the best past mean above the bottom gp_escape_below of the
    #: return's range, or anywhere where no bound is known -- and while the trust region is at least tr_radius,
    #: the proposal is the local step: no global step (session 25: near LQR's optimum the GP steps realised
    #: worse than the local ones)
    gp_refine: bool = True
    #: the GP's expected improvement is over its best posterior mean at the past policies (plug-in EI) instead
    #: of their best observed mean, which with 10-trial batches is an upward-biased pick
    gp_plugin: bool = False
    #: the escape's expected improvement (gp_escape) is plug-in EI, over the GP's best posterior mean at the past
    #: policies: where the GP reads the best batch as a lucky one, EI over that batch vanishes across the box
    gp_escape_plugin: bool = False
    #: where the testbed declares an upper bound on the return (return_upper_bound), the GP step's expected
    #: improvement is that of min(f, bound) and its predicted return is capped at the bound: a GP mean above a
    #: return no policy can have is extrapolation (session 28)
    gp_clip_to_bound: bool = False
    #: the standard error of each past policy's mean (policy_means: "improved", the GP's noise, the region's
    #: beats and harm) shrinks the within variance of the policy's trials towards the median of the policies'
    #: within variances with this many prior degrees of freedom (moderated variances, Smyth 2004), so that a
    #: batch whose 10 trials happened to agree (acrobot: none fell) is not read as exact; 0: each policy's own
    batch_noise_prior_df: float = 0.0
    #: the no-worse guard (TrustRegionISPSLearner.guard_update): where the first policy is good (guard_above), the
    #: last guard_window steps' trials having a mean tr_z standard errors below the first policy's is a strike,
    #: and after the k-th strike the next min(2^(k-1), guard_max_wait) batches re-run the first policy; a window
    #: not below takes a strike back
    guard: bool = True
    #: steps in the guard's window
    guard_window: int = 5
    #: ... where the first policy's mean lies above R_worst + guard_above (U_max - R_worst) (the top quarter of the
    #: return's range; never where the testbed declares no bounds)
    guard_above: float = 0.75
    #: the longest run of re-runs of the first policy after a strike
    guard_max_wait: int = 16
    #: once the run has improved on its first policy (where the guard does not judge by the first policy), the
    #: guard judges the window by the best policy first run before it: tr_z standard errors below the mean of
    #: every trial at that theta is a strike, and the re-runs after it run that theta (session 27: not adopted)
    guard_best: bool = False
    #: before the first step, re-run the first policy until its theta holds 1 + guard_confirm batches, where
    #: the mean of its trials plus tr_z standard errors reaches the guard's quarter (guard_above), so that
    #: whether the guard applies, and the reference it judges steps by, rest on more than one batch; 0: never
    #: (measured in session 21 and not adopted: docs/results.md)
    guard_confirm: int = 0

    #: the final policy (recommend) is the best of the local search's answer and the past policies by
    #: U_cov - lcb_lambda * se, U_cov counting the share of each one's trajectories that the memory does not
    #: cover at the worst return (see TrustRegionISPSLearner.covered_bound; no effect where the testbed
    #: declares no step_reward_lower_bound)
    recommend_coverage: bool = False
    #: the local search maximises U_cov - lcb_lambda * se instead of U_hat - lcb_lambda * se (U_cov: see
    #: TrustRegionISPSLearner.covered_bound), and its prediction is U_cov: a step away from the data pays for
    #: the trajectories the memory does not cover at the worst return (no effect where the testbed declares
    #: no step_reward_lower_bound; session 28)
    objective_coverage: bool = False
    #: what objective_coverage counts the uncovered trajectories at: "worst" (R_worst, the testbed's bound) or
    #: "last" (the mean return of the policy run last: a step away from the data is credited with c~ of its
    #: estimated gain over the robot's current policy; needs no reward bound; session 29)
    coverage_fill: str = "worst"

    #: step direction in the trust region: "natural" (F^-1 g, F the trajectory Fisher information at the
    #: ascent's start; first trial step on the KL boundary) or "gradient" (steepest ascent in parameter units)
    tr_metric: str = "natural"
    #: stop an ascent once an accepted step reaches this fraction of the radius (one trust-region step per batch)
    tr_boundary: float = 0.25

    def __post_init__(self):
        super().__post_init__()
        if self.explore_gate not in ("improved", "always"):
            raise ValueError(f"explore_gate must be 'improved' or 'always', got {self.explore_gate!r}")
        for name in ("se_form", "se_form_improved"):
            form = getattr(self, name)
            if form not in ReturnEstimator.SE_FORMS:
                raise ValueError(f"{name} must be one of {ReturnEstimator.SE_FORMS}, got {form!r}")
            if form == "per_decision" and self.estimate != "per_decision":
                raise ValueError(f"{name} 'per_decision' needs estimate 'per_decision'")
        if self.coverage_fill not in ("worst", "last"):
            raise ValueError(f"coverage_fill must be 'worst' or 'last', got {self.coverage_fill!r}")
        if self.tr_metric not in ("natural", "gradient"):
            raise ValueError(f"tr_metric must be 'natural' or 'gradient', got {self.tr_metric!r}")
        if not self.tr_boundary > 0:
            raise ValueError(f"tr_boundary must be > 0 (above 1: never stop at the boundary), got {self.tr_boundary!r}")
        if self.ess_threshold_mode != "absolute":
            raise ValueError("isps uses an absolute ESS threshold (ess_threshold_mode 'absolute')")
        if not self.lcb_lambda >= 0:
            raise ValueError(f"lcb_lambda must be >= 0, got {self.lcb_lambda!r}")
        if not 0 < self.tr_min_radius <= self.tr_radius <= self.tr_max_radius:
            raise ValueError("need 0 < tr_min_radius <= tr_radius <= tr_max_radius")
        if not self.tr_factor > 1:
            raise ValueError(f"tr_factor must be > 1, got {self.tr_factor!r}")
        if not self.tr_refine_factor >= 1:
            raise ValueError(f"tr_refine_factor must be >= 1, got {self.tr_refine_factor!r}")
        if int(self.explore_harm) != self.explore_harm or self.explore_harm < 0:
            raise ValueError(f"explore_harm must be an integer >= 0, got {self.explore_harm!r}")
        if not self.gp_grow_z >= 0:
            raise ValueError(f"gp_grow_z must be >= 0, got {self.gp_grow_z!r}")
        if not self.tr_z > 0:
            raise ValueError(f"tr_z must be > 0, got {self.tr_z!r}")
        if not 0 <= self.gp_safe_fraction < np.inf:
            raise ValueError(f"gp_safe_fraction must be finite and >= 0, got {self.gp_safe_fraction!r}")
        if self.gp_escape_compare not in ("never", "smallest", "always"):
            raise ValueError(
                f"gp_escape_compare must be 'never', 'smallest' or 'always', got {self.gp_escape_compare!r}")
        if self.gp_safe_reference not in ("lower_bound", "mean"):
            raise ValueError(f"gp_safe_reference must be 'lower_bound' or 'mean', got {self.gp_safe_reference!r}")
        if not 0 <= self.explore_ei < np.inf:
            raise ValueError(f"explore_ei must be finite and >= 0, got {self.explore_ei!r}")
        if not 0 <= self.gp_escape_below <= 1:
            raise ValueError(f"gp_escape_below must lie in [0, 1], got {self.gp_escape_below!r}")
        if not 0 <= self.batch_noise_prior_df < np.inf:
            raise ValueError(f"batch_noise_prior_df must be finite and >= 0, got {self.batch_noise_prior_df!r}")
        if not 0 <= self.guard_above <= 1:
            raise ValueError(f"guard_above must lie in [0, 1], got {self.guard_above!r}")
        if int(self.guard_window) != self.guard_window or self.guard_window < 1:
            raise ValueError(f"guard_window must be an integer >= 1, got {self.guard_window!r}")
        if int(self.guard_max_wait) != self.guard_max_wait or self.guard_max_wait < 1:
            raise ValueError(f"guard_max_wait must be an integer >= 1, got {self.guard_max_wait!r}")
        if int(self.guard_confirm) != self.guard_confirm or self.guard_confirm < 0:
            raise ValueError(f"guard_confirm must be an integer >= 0, got {self.guard_confirm!r}")
        if not 0 <= self.explore_harm_fraction < 1:
            raise ValueError(f"explore_harm_fraction must lie in [0, 1), got {self.explore_harm_fraction!r}")
        if not 0 <= self.improve_fraction < 1:
            raise ValueError(f"improve_fraction must lie in [0, 1), got {self.improve_fraction!r}")


class PessimisticSearch(ESSSearch):
    """:class:`ESSSearch` on LCB(theta) in a KL trust region around each ascent's start.

    The objective is LCB(theta) = U_hat - lcb_lambda * se(theta) (module docstring); a step is admissible when ESS(theta) >= the configured floor **and**
    the trajectory KL divergence from the start, estimated on the start policy's own
    trials,

        D(theta) = mean_{i in start's trials} [log P(tau_i; theta_start) - log P(tau_i; theta)],

    is at most ``radius`` (nats).  The dynamics cancel in the difference, so D needs
    only the policy's log-probabilities, which the ESS check computes anyway.
    """

    def __init__(self, policy, config):
        super().__init__(policy, config)
        #: the trust-region radius in nats (set by the learner before each search)
        self.radius = float(config.tr_radius)
        self._centre: tuple[np.ndarray, np.ndarray] | None = None  # (trial rows, their log w at the start)
        self._fisher = None  # g -> F^-1 g at the current ascent's start
        self._last_divergence = 0.0
        #: the standard error the search uses (the learner sets se_form or se_form_improved before each search)
        self.se_form = config.se_form
        #: the return the objective counts the uncovered trajectories at (objective_coverage: R_worst or the last
        #: policy's mean, coverage_fill; set by the learner before each search), else None
        self.fill: float | None = None

    def estimator(self, memory: TrialMemory) -> ReturnEstimator:
        est = super().estimator(memory)
        est.se_form = self.se_form
        return est

    def objective(self, e: Estimate) -> np.ndarray:
        with np.errstate(divide="ignore"):
            return self.value(e) - self.config.lcb_lambda * e.se

    def value(self, e: Estimate) -> np.ndarray:
        """The estimate of U the objective bounds, shape (K,): U_hat, or with :attr:`fill` F set, U_cov =
        c~ U_hat + (1 - c~) F, c~ = min(1, e.coverage) (:meth:`TrustRegionISPSLearner.covered_bound`)."""
        return e.u_hat if self.fill is None else covered_value(e.u_hat, e.coverage, self.fill)

    def divergence(self, est, theta: np.ndarray) -> float:
        """D(theta) from the current ascent's start (nats), and the log weights log w(theta) of shape (N,)."""
        log_w = est.log_weights(theta)
        rows, log_w0 = self._centre
        return float(np.mean(log_w0 - log_w[rows])), log_w

    def admissible(self, est, theta, thr) -> bool:
        est.ess_checks += 1
        d, log_w = self.divergence(est, theta)
        self._last_divergence = d
        return d <= self.radius and float(np.exp(log_ess(log_w))) >= thr

    def stop_after_step(self) -> bool:
        """Stop the ascent when its accepted step reached ``tr_boundary`` of the radius."""
        return self._last_divergence >= self.config.tr_boundary * self.radius

    def precondition(self, g: np.ndarray) -> np.ndarray:
        """The natural direction F^-1 g (F at the ascent's start), or g with ``tr_metric`` "gradient"."""
        return g if self._fisher is None else self._fisher(g)

    def first_step(self, g: np.ndarray, d: np.ndarray, slope: float) -> float:
        if self._fisher is None:  # steepest ascent: ours's first step
            return super().first_step(g, d, slope)
        return float(np.sqrt(2.0 * self.radius / slope))  # d^T F d = g^T F^-1 g = slope: on the KL boundary

    def centre_at(self, est, theta: np.ndarray) -> None:
        """Centre the trust region on ``theta``: its trials, their log weights and (natural metric) F^-1."""
        theta = np.asarray(theta, dtype=float)
        memory = est.memory
        j = np.flatnonzero(np.all(memory.policy_thetas == theta, axis=1))
        rows = np.flatnonzero(np.isin(memory.arrays().policy_index, j))
        if rows.size == 0:  # not a past policy: its neighbourhood is measured on every trial
            rows = np.arange(memory.n_trials)
        self._centre = (rows, est.log_weights(theta)[rows])
        self._fisher = None
        if self.config.tr_metric == "natural":
            try:
                c = linalg.cho_factor(est.fisher_information(theta, rows))
            except (linalg.LinAlgError, ValueError):  # singular or not finite: steepest ascent
                return
            self._fisher = lambda g: linalg.cho_solve(c, g)

    def _ascend(self, est, theta, u, ess, thr, evals0):
        self.centre_at(est, theta)
        return super()._ascend(est, theta, u, ess, thr, evals0)


class TrustRegionISPSLearner(Learner):
    """The ``isps`` learner (module docstring): pessimistic memory search in a self-calibrating trust region.

    Parameters
    ----------
    policy : Policy
    config : ISPSConfig
    rng : numpy.random.Generator
        One integer is drawn from it at construction: the seed of the GP step's generator.
        Given the memory, that seed and the trust-region state, a proposal is deterministic.
    """

    config_class = ISPSConfig

    def __init__(self, policy: Policy, config: ISPSConfig, rng: np.random.Generator):
        super().__init__(policy, config, rng)
        #: seed of the global step's generator (with the number of policies: deterministic given the memory)
        self.seed = int(rng.integers(0, 2**31 - 1))
        #: the last fit of fit_gp: (its inputs, the GP, the state of its generator after the fit)
        self._gp_fit: tuple | None = None
        self.search = PessimisticSearch(policy, config)
        #: side of the global step's region (fraction of the box), its failure count and last step
        self.region = float(config.gp_region)
        self._failures = 0
        self._last_global: tuple[np.ndarray, float] | None = None
        #: the next global step whose incumbent has one batch re-runs it (gp_replicate)
        self._replicate = False
        #: global steps whose realised mean was significantly below the first policy's
        self.harm = 0
        #: the trust region's current radius (nats of trajectory KL)
        self.radius = float(config.tr_radius)
        #: the last local proposal: theta, the U_hat predicted for it, its KL from the ascent's start
        self._last: tuple[np.ndarray, float, float] | None = None
        #: was that proposal refining (gp_refine): its kept prediction grows the radius by tr_refine_factor
        self._last_refining = False
        #: the last calibration: (realised mean, z score) or None
        self.last_calibration: tuple[float, float] | None = None
        self.last_result = None
        #: the no-worse guard: strikes, re-runs of the first policy still to come, the last step it has to judge
        #: and the memory's policy indices of the last guard_window steps
        self.strikes = 0
        self.guard_wait = 0
        self._last_step: np.ndarray | None = None
        self._window: list[int] = []
        #: the theta the guard's re-runs run (None: the first policy's)
        self._guard_theta: np.ndarray | None = None

    # ------------------------------------------------------------------ trust region
    def _calibrate(self, memory: TrialMemory) -> None:
        """Resize the region from the realised mean of the last proposal's trials."""
        if self._last is None:
            return
        theta, predicted, divergence = self._last
        rows = [i for i, p in enumerate(memory.policies) if np.array_equal(p.theta, theta)]
        if not rows:
            return  # its trials are not in yet (or never came): keep the region
        self._last = None
        idx = memory.arrays().policy_index
        R = memory.returns(self.config.gamma)[np.isin(idx, rows)]
        realised = float(np.mean(R))
        se = float(np.std(R, ddof=1) / np.sqrt(R.size)) if R.size > 1 else 0.0
        cfg = self.config
        z = (realised - predicted) / max(se, 1e-12 * max(1.0, abs(predicted)))
        self.last_calibration = (realised, float(z))
        if z < -cfg.tr_z:  # significantly worse than predicted: the model was trusted too far
            self.radius = max(self.radius / cfg.tr_factor, cfg.tr_min_radius)
        elif z > -1.0 and divergence >= cfg.tr_boundary * self.radius:  # as good as predicted, at the boundary
            factor = cfg.tr_refine_factor if self._last_refining else cfg.tr_factor
            self.radius = min(self.radius * factor, cfg.tr_max_radius)

    def restore(self, values: dict) -> None:
        """Take back the trust-region state from the last recorded progress values (resume)."""
        r = values.get("tr_radius")
        if isinstance(r, (int, float)) and np.isfinite(r) and r > 0:
            self.radius = float(r)
        g = values.get("gp_region")
        if isinstance(g, (int, float)) and np.isfinite(g) and g > 0:
            self.region = float(g)
            self._failures = int(values.get("gp_failures", 0) or 0)
        h = values.get("gp_harm")
        if isinstance(h, (int, float)) and np.isfinite(h) and h >= 0:
            self.harm = int(h)
        self._replicate = values.get("gp_replicate_next") == 1.0  # older bags: none pending
        strikes, wait = values.get("guard_strikes"), values.get("guard_wait")
        if isinstance(strikes, (int, float)) and np.isfinite(strikes) and strikes >= 0:
            self.strikes = int(strikes)
        if isinstance(wait, (int, float)) and np.isfinite(wait) and wait >= 0:
            self.guard_wait = int(wait)
        theta = self._theta_of(values)
        if values.get("guard_fallback") == 1.0 and values.get("guard_reference") == 1.0 and self.guard_wait > 0:
            self._guard_theta = theta  # re-runs of the best policy still to come (older bags: the first policy)
        if values.get("guard_fallback") == 0.0 and values.get("gp_replicate") != 1.0:
            self._last_step = theta  # the step the guard has still to judge (its window refills after a resume)
        if theta is None:
            return
        if values.get("global_step") == 1.0:
            try:
                self._last_global = (theta, float(values["gp_best_before"]),
                                     float(values.get("gp_best_before_se", 0.0)))  # older bags: no s.e.
            except (KeyError, TypeError, ValueError):
                pass
            return
        try:
            pred, div = float(values["u_hat"]), float(values["tr_divergence"])
        except (KeyError, TypeError, ValueError):
            return
        if np.isfinite(pred) and np.isfinite(div):
            self._last = (theta, pred, div)
            self._last_refining = values.get("gp_refine") == 1.0  # older bags: not recorded, so not refining

    def _theta_of(self, values: dict) -> np.ndarray | None:
        """The policy (n,) of recorded progress values (``theta_<name>``); None where one is missing or not finite."""
        try:
            theta = np.array([float(values[f"theta_{n}"]) for n in self.policy.param_names])
        except (KeyError, TypeError, ValueError):
            return None
        return theta if np.all(np.isfinite(theta)) else None

    # ------------------------------------------------------------------ proposals
    def propose(self, memory: TrialMemory) -> Proposal:
        """The local step, unless its lower bound gains less than ``explore_below`` standard errors
        and the GP expects at least ``explore_ei`` standard errors of improvement (before the run has
        improved: any positive improvement): then the GP step.  A run that only refines (:meth:`refining`)
        takes the local step."""
        self._calibrate(memory)
        self._calibrate_region(memory)
        self.guard_update(memory)
        improved = self._prepare_search(memory)
        result = self.last_result = self.search.search(memory)
        est = self.search._estimator
        se0 = float(est.evaluate(result.path[0], baseline=False).se[0])  # se needs no baseline
        gain = float(result.objective - result.start_u_hat)
        d = result.diagnostics()
        d.update({"lcb": float(result.objective), "lcb_gain": gain, "start_se": se0, "tr_radius": self.radius,
                  "se_per_decision": float(self.search.se_form == "per_decision"),
                  "gp_region": self.region, "gp_failures": float(self._failures), "gp_harm": float(self.harm)})
        if self.last_calibration is not None:
            d["realised_last"], d["tr_z"] = self.last_calibration
        best = self._guard_theta is not None
        waiting = self.guard_wait > 0 and (best or self.guard_applies(memory))
        if waiting or self.guard_confirms(memory):  # the guard: re-run its reference (the first or the best policy)
            self.guard_wait -= int(waiting)
            thetas, means, _ = self.theta_means(memory)
            k = int(np.flatnonzero(np.all(thetas == self._guard_theta, axis=1))[0]) if best else 0
            theta, predicted = thetas[k], float(means[k])
            if self.guard_wait == 0:
                self._guard_theta = None
            self._last = None  # not a step of the trust region (nor of the GP's region)
            e = est.evaluate(theta)
            d.update({"global_step": 0.0, "guard_fallback": 1.0, "guard_strikes": float(self.strikes),
                      "guard_wait": float(self.guard_wait), "guard_reference": float(best),
                      "gp_replicate_next": float(self._replicate),
                      "predicted": predicted, "u_hat": float(e.u_hat[0]), "ess": float(e.ess[0]),
                      "tr_divergence": float("nan")})
            return Proposal(theta, self.config.trials_per_iteration, d)
        d.update({"guard_fallback": 0.0, "guard_strikes": float(self.strikes), "guard_wait": float(self.guard_wait)})
        harm_stop = 0 < self.config.explore_harm <= self.harm
        refine = self.refining(memory, improved)
        d.update({"gp_refine": float(refine), "improved": float(improved)})
        if not gain >= self.config.explore_below * se0 and memory.n_trials >= 2 and not harm_stop and not refine:
            theta, predicted, ei, rep = self._global_step(memory)
            gated = self.gated(improved)
            escape = 0.0
            refused = theta is None or ei < self.config.explore_ei * se0
            compare = self.config.gp_escape_compare == "always" or (
                self.config.gp_escape_compare == "smallest" and self.region <= self.config.gp_region_min)
            if (self.config.gp_escape and gated and (refused or compare)
                    and self.escape_allowed(memory)):
                t2, p2, ei2, _ = self._global_step(memory, region=self.config.gp_region_max,
                                                   plugin=self.config.gp_plugin or self.config.gp_escape_plugin)
                if t2 is not None and ei2 >= self.config.explore_ei * se0 and (refused or ei2 > ei):
                    theta, predicted, ei, rep, escape = t2, p2, ei2, None, 1.0
            d["gp_escape"] = escape
            d.update({"gp_predicted": predicted, "gp_ei": ei,
                      "gp_safe_empty": float(theta is None)})  # nothing safe in the region: the local step
            if theta is not None and ((not gated and ei > 0) or (gated and ei >= self.config.explore_ei * se0)):
                _, means, sems = self.policy_means(memory)
                b = int(np.argmax(means))
                best, best_se = float(means[b]), float(sems[b])
                if rep is None:
                    self._last, self._last_global = None, (np.array(theta), best, best_se)
                    self._last_step = np.array(theta)
                else:  # re-run the incumbent: not a step of the region's search
                    (theta, predicted), self._replicate = rep, False
                    self._last, self._last_global = None, None
                d["gp_replicate"] = float(rep is not None)
                d["gp_replicate_next"] = float(self._replicate)
                e = est.evaluate(theta)
                d.update({"global_step": 1.0, "predicted": predicted, "gp_best_before": best,
                          "gp_best_before_se": best_se, "u_hat": float(e.u_hat[0]), "ess": float(e.ess[0]),
                          "tr_divergence": float("nan")})
                return Proposal(theta, self.config.trials_per_iteration, d)
        div = float(self.search.divergence(est, result.theta)[0]) if result.inner_iterations else 0.0
        d["gp_replicate_next"] = float(self._replicate)
        predicted = float(result.u_hat)
        if self.search.fill is not None:  # objective_coverage: the estimate the step maximised a bound of
            predicted = float(self.search.value(est.evaluate(result.theta))[0])
        self._last = (np.array(result.theta), predicted, div)
        self._last_refining = refine
        self._last_step = np.array(result.theta)
        d.update({"global_step": 0.0, "predicted": predicted, "tr_divergence": div})
        return Proposal(result.theta, self.config.trials_per_iteration, d)

    def recommend(self, memory: TrialMemory) -> Proposal:
        """The final policy: the local search's answer (the best lower bound), never an exploratory step."""
        self._prepare_search(memory)
        result = self.search.search(memory)
        d = result.diagnostics()
        d.update({"lcb": float(result.objective), "tr_radius": self.radius, "global_step": 0.0,
                  "predicted": float(result.u_hat)})
        theta = result.theta
        if self.config.recommend_coverage and memory.n_trials:
            cands = np.vstack([np.asarray(result.theta, float)[None], memory.policy_thetas])
            u_cov, se, coverage, u_hat = self.covered_bound(memory, cands)
            score = u_cov - self.config.lcb_lambda * se
            k = int(np.argmax(score))  # ties: the local answer
            theta = cands[k]
            d.update({"lcb": float(score[k]), "coverage": float(coverage[k]), "u_cov": float(u_cov[k]),
                      "coverage_local": float(coverage[0]), "recommend_past_policy": float(k > 0),
                      "predicted": float(u_hat[k])})
        return Proposal(theta, self.config.trials_per_iteration, d)

    def covered_bound(self, memory: TrialMemory, thetas: np.ndarray):
        """U_cov(theta): U_hat with the share of theta's trajectories the memory does not cover at the worst return.

        The self-normalised estimate spreads all of pi_theta's probability over the trajectories
        in memory.  The mean raw importance weight c(theta) = (1/N) sum_i w_i(theta), w_i the
        ratio to the mixture of past policies (eq. 5.1), has expectation 1; far from the data it
        falls below 1 because trajectories theta would produce are missing, and those are the
        ones whose likelihood ratio moves most with theta: long excursions from the equilibrium,
        the falls.  So with c~ = min(1, c),

            U_cov(theta) = c~ U_hat(theta) + (1 - c~) R_worst,

        R_worst = b sum_{t < L} gamma^t, b the testbed's ``step_reward_lower_bound`` and L the
        memory's reward length; U_cov = U_hat where no bound is known.  Shift- and
        scale-equivariant like U_hat, with b shifted and scaled as the rewards are.  c is
        computed in log space (logsumexp).

        Parameters
        ----------
        memory : TrialMemory
        thetas : ndarray, shape (K, n)

        Returns
        -------
        u_cov, se, coverage, u_hat : ndarray, shape (K,)
            U_cov, the search's standard error of U_hat, c(theta) and U_hat.
        """
        est = self.search.estimator(memory)
        thetas = np.atleast_2d(np.asarray(thetas, float))
        u_hat, se, coverage = np.empty(len(thetas)), np.empty(len(thetas)), np.empty(len(thetas))
        for k, theta in enumerate(thetas):  # one at a time: the baseline's buffers grow with K x T x N
            e = est.evaluate(theta)
            u_hat[k], se[k], coverage[k] = e.u_hat[0], e.se[0], e.coverage[0]
        worst = self.worst_return(memory)
        if worst is None:
            return u_hat, se, coverage, u_hat
        return covered_value(u_hat, coverage, worst), se, coverage, u_hat

    def worst_return(self, memory: TrialMemory) -> float | None:
        """R_worst = b sum_{t < L} gamma^t: the testbed's ``step_reward_lower_bound`` b over the memory's reward
        length L; None where no bound is known."""
        b = step_reward_lower_bound(memory.testbed)
        if b is None:
            return None
        L = memory.arrays().rewards.shape[1]
        return float(b * np.sum(self.config.gamma ** np.arange(L)))

    def escape_allowed(self, memory: TrialMemory) -> bool:
        """May ``gp_escape`` search the whole box: is the best past mean below R_worst + ``gp_escape_below``
        (U_max - R_worst)?  Always with ``gp_escape_below`` 1; never, below 1, where a bound is unknown."""
        f = self.config.gp_escape_below
        if f >= 1:
            return True
        worst, upper = self.worst_return(memory), return_upper_bound(memory.testbed)
        if worst is None or upper is None:
            return False
        _, means, _ = self.policy_means(memory)
        return bool(np.max(means) < worst + f * (upper - worst))

    def refining(self, memory: TrialMemory, improved: bool) -> bool:
        """Does the run only refine (``gp_refine``): has it improved on its first policy (``improved``, from
        :meth:`improved`) with a best past mean that :meth:`escape_allowed` no longer counts as low in the
        return's range, and is the trust region at least as large as it started (``tr_radius``: it has grown
        after predictions that held at least as often as it shrank after ones that failed)?  Then every proposal
        is the local step."""
        return bool(self.config.gp_refine and memory.n_trials >= 2 and improved and self.radius >= self.config.tr_radius
                    and not self.escape_allowed(memory))

    def _prepare_search(self, memory: TrialMemory) -> bool:
        """Hand the search the trust region's radius and the standard error for the run's state (se_form*).

        Returns whether the run has improved on its first policy (:meth:`improved`).
        """
        self.search.radius = self.radius
        improved = self.improved(memory)
        cfg = self.config
        self.search.se_form = cfg.se_form_improved if improved else cfg.se_form
        self.search.fill = self.coverage_fill(memory) if cfg.objective_coverage and memory.n_trials else None
        return improved

    def coverage_fill(self, memory: TrialMemory) -> float | None:
        """The return ``objective_coverage`` counts the uncovered trajectories at: R_worst (:meth:`worst_return`;
        None where no bound is known) or, with ``coverage_fill`` "last", the mean return of the policy run last."""
        if self.config.coverage_fill == "worst":
            return self.worst_return(memory)
        idx = memory.arrays().policy_index
        R = memory.returns(self.config.gamma)
        return float(np.mean(R[idx == idx[-1]]))

    def improved(self, memory: TrialMemory) -> bool:
        """Is the best past policy's mean return above the first policy's by more than ``tr_z`` standard errors,
        and (``improve_fraction``) by that fraction of the first mean's distance to the return's upper bound?

        The first policy is the first batch, and every later batch is a later policy, re-runs of the first
        included; with ``improve_pooled_start`` the first policy is the mean of every trial at its theta, and
        its re-runs (the guard's, a replication) are not later policies.  With ``improve_multiplicity`` the z
        is Bonferroni's for the best of the later policies.
        """
        thetas, means, sems = self.policy_means(memory)
        cfg = self.config
        start = np.arange(means.size) == 0  # (J,) the batches that are the first policy
        if cfg.improve_pooled_start:
            start = np.all(thetas == thetas[0], axis=1)
        if start.all():
            return False
        m0, s0 = means[0], sems[0]
        if start.sum() > 1:
            _, pooled, pooled_se = self.theta_means(memory)
            m0, s0 = pooled[0], pooled_se[0]
        later = np.flatnonzero(~start)
        b = int(later[np.argmax(means[later])])
        gain = means[b] - m0
        z = cfg.tr_z
        if cfg.improve_multiplicity and later.size > 1:  # the best of the later policies: Bonferroni
            z = float(special.ndtri(1.0 - special.ndtr(-cfg.tr_z) / later.size))
        if not gain > z * np.hypot(sems[b], s0):
            return False
        bound = return_upper_bound(memory.testbed)
        return bool(not cfg.improve_fraction or bound is None or gain >= cfg.improve_fraction * (bound - m0))

    def gated(self, improved: bool) -> bool:
        """Does exploration have to prove itself (the EI gate, significant beats to grow the region)?

        Once the run has improved on its first policy, or always with ``explore_gate`` "always".
        """
        return self.config.explore_gate == "always" or improved

    def policy_means(self, memory: TrialMemory) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Every past policy's theta (J, n), mean return (J,) and its standard error (J,).

        The standard error is sqrt(s^2 / n) from the policy's n trials, s^2 their within variance (n = 1: the
        pooled one); with ``batch_noise_prior_df`` d > 0, s^2 is moderated to (d s0^2 + (n - 1) s^2) / (d + n - 1),
        s0^2 the median within variance of the policies with n > 1 (a policy with n = 1 gets s0^2).
        """
        return self._group_means(memory, memory.arrays().policy_index)

    def theta_means(self, memory: TrialMemory) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """As :meth:`policy_means`, with the trials of every past policy that has the same theta pooled.

        Returns the distinct thetas (K, n) in the order they were first run (row 0: the first policy), the
        mean return of all their trials (K,) and its standard error (K,).
        """
        thetas = memory.policy_thetas
        first = np.argmax(np.all(thetas[:, None, :] == thetas[None, :, :], axis=2), axis=1)  # (J,) first equal
        return self._group_means(memory, first[memory.arrays().policy_index])

    def _group_means(self, memory: TrialMemory, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Theta (K, n), mean return (K,) and standard error (K,) of each policy index in ``idx`` (N,) with trials."""
        R = memory.returns(self.config.gamma)
        J = len(memory.policies)
        n = np.bincount(idx, minlength=J).astype(float)
        mean = np.bincount(idx, weights=R, minlength=J) / np.maximum(n, 1)
        var = np.bincount(idx, weights=(R - mean[idx]) ** 2, minlength=J) / np.maximum(n - 1, 1)
        pooled = float(np.sum(var * np.maximum(n - 1, 0)) / max(np.sum(np.maximum(n - 1, 0)), 1))
        var = np.where(n > 1, var, pooled)
        df0 = self.config.batch_noise_prior_df
        if df0 > 0 and np.any(n > 1):  # moderated: (df0 s0^2 + (n - 1) s^2) / (df0 + n - 1), s0^2 the median
            var = moderated_variances(var, n, df0)
        keep = n > 0
        return memory.policy_thetas[keep], mean[keep], np.sqrt(var[keep] / n[keep])

    # ------------------------------------------------------------------ the no-worse guard
    def guard_threshold(self, memory: TrialMemory) -> float | None:
        """R_worst + ``guard_above`` (U_max - R_worst): where the first policy's mean counts as good; None where
        the testbed declares no bounds."""
        worst, upper = self.worst_return(memory), return_upper_bound(memory.testbed)
        return None if worst is None or upper is None else worst + self.config.guard_above * (upper - worst)

    def guard_applies(self, memory: TrialMemory) -> bool:
        """Is the guard on (``guard``) and the first policy good: the mean of all trials at its theta above
        :meth:`guard_threshold`?  Never where the testbed declares no bounds."""
        if not self.config.guard or not memory.n_trials:
            return False
        threshold = self.guard_threshold(memory)
        if threshold is None:
            return False
        _, means, _ = self.theta_means(memory)
        return bool(means[0] > threshold)

    def guard_confirms(self, memory: TrialMemory) -> bool:
        """Is the next batch a confirmation of the first policy (``guard_confirm``): has no step been run yet,
        does its theta hold at most ``guard_confirm`` batches, and does the mean of its trials plus ``tr_z``
        standard errors reach :meth:`guard_threshold`?  Never where no bound is known.

        Stateless (a function of the memory), so a resumed run confirms exactly as it would have."""
        cfg = self.config
        if not cfg.guard or not cfg.guard_confirm or not memory.n_trials:
            return False
        thetas = memory.policy_thetas
        if not np.all(thetas == thetas[0]) or len(thetas) > cfg.guard_confirm:
            return False
        threshold = self.guard_threshold(memory)
        if threshold is None:
            return False
        _, means, sems = self.theta_means(memory)
        return bool(means[0] + cfg.tr_z * sems[0] > threshold)

    def guard_update(self, memory: TrialMemory) -> None:
        """Judge the steps once the last one's trials are in.

        The window is the batches of the last ``guard_window`` steps (local or GP proposals: neither the
        guard's re-runs of the first policy nor the GP step's replications); a strike does not clear it.  Once
        it is full, it is a strike if the mean of its trials lies ``tr_z`` standard errors of the difference
        (hypot of the window's and the reference's) below the mean of all trials at the first policy's theta:
        with k the strikes net of those taken back, the next min(2^(k-1), ``guard_max_wait``) batches re-run
        the first policy.  A full window that is not below takes one strike back.
        """
        if self._last_step is None:
            return
        hit = np.flatnonzero(np.all(memory.policy_thetas == self._last_step, axis=1))
        if hit.size == 0:
            return  # its trials are not in yet
        self._last_step = None
        self._window = (self._window + [int(hit[-1])])[-self.config.guard_window:]
        if len(self._window) < self.config.guard_window:
            return
        ref, by_best = self.guard_reference(memory)
        if ref is None:
            return
        R = memory.returns(self.config.gamma)
        Rw = R[np.isin(memory.arrays().policy_index, self._window)]
        thetas, means, sems = self.theta_means(memory)
        if np.mean(Rw) < means[ref] - self.config.tr_z * np.hypot(np.std(Rw, ddof=1) / np.sqrt(Rw.size), sems[ref]):
            self.strikes += 1
            self.guard_wait = int(min(2 ** (self.strikes - 1), self.config.guard_max_wait))
            self._guard_theta = np.array(thetas[ref]) if by_best else None
        else:
            self.strikes = max(self.strikes - 1, 0)

    def guard_reference(self, memory: TrialMemory) -> tuple[int | None, bool]:
        """The distinct theta (a row of :meth:`theta_means`) the guard judges the window's steps by, and whether it
        is the best policy: (0, False), the first policy, where :meth:`guard_applies`; else, with ``guard_best``
        and once the run has :meth:`improved`, (the theta with the best mean among those first run before the
        window's steps and none of them, True), so that a run still improving is never judged by its own latest
        step; (None, False): the guard does not judge."""
        if self.guard_applies(memory):
            return 0, False
        if not (self.config.guard and self.config.guard_best and self._window and self.improved(memory)):
            return None, False
        thetas, means, _ = self.theta_means(memory)
        P = memory.policy_thetas
        first = np.array([np.flatnonzero(np.all(P == t, axis=1))[0] for t in thetas])  # (K,) first run
        in_window = np.array([np.any(np.all(P[self._window] == t, axis=1)) for t in thetas])
        before = (first < min(self._window)) & ~in_window
        if not before.any():
            return None, False
        return int(np.flatnonzero(before)[np.argmax(means[before])]), True

    def _calibrate_region(self, memory: TrialMemory) -> None:
        """Resize the global step's region: grow after a step that beat the best mean (once improved: by ``gp_grow_z``
        standard errors), shrink after two that did not beat it."""
        if self._last_global is None:
            return
        theta, best_before, best_se = self._last_global
        thetas, means, sems = self.policy_means(memory)
        hit = np.flatnonzero(np.all(thetas == theta, axis=1))
        if hit.size == 0:
            return
        self._last_global = None
        cfg = self.config
        improved = self.improved(memory)
        if self.harmful(memory, means[hit[0]], sems[hit[0]], means[0], sems[0], improved):
            self.harm += 1
        beat = means[hit[0]] - best_before
        grow_z = cfg.gp_grow_z if self.gated(improved) else 0.0
        if beat > grow_z * np.hypot(sems[hit[0]], best_se):
            self.region, self._failures = min(2 * self.region, cfg.gp_region_max), 0
        elif beat <= 0:  # (a beat within the noise is neither a success nor a failure)
            self._failures += 1
            if self._failures >= 2:
                smallest = self.region <= cfg.gp_region_min
                poor = not improved or (cfg.gp_restart_poor and self.escape_allowed(memory))
                if smallest and cfg.gp_restart_unimproved and poor:
                    self.region, self._failures = cfg.gp_region_max, 0  # TuRBO's restart, for a run still at its start
                    return  # (or, gp_restart_poor, one whose best is still low in the return's range)
                if smallest and cfg.gp_replicate:
                    self._replicate = True
                self.region, self._failures = max(self.region / 2, cfg.gp_region_min), 0

    def harmful(self, memory: TrialMemory, mean: float, se: float, m0: float, s0: float, improved: bool) -> bool:
        """Does a global step whose batch has mean ``mean`` (standard error ``se``) count towards ``explore_harm``?

        Its deficit to the first policy's mean m0 (standard error s0) exceeds ``tr_z`` standard errors of the
        difference and (``explore_harm_fraction`` f) f (U_max - m0), where the return's upper bound U_max is known;
        with ``explore_harm_improved``, only once the run has improved (``improved``, :meth:`improved`).
        """
        cfg = self.config
        deficit = m0 - mean
        if not deficit > cfg.tr_z * np.hypot(se, s0):
            return False
        if cfg.explore_harm_improved and not improved:
            return False
        bound = return_upper_bound(memory.testbed)
        f = cfg.explore_harm_fraction
        return bool(not f or bound is None or deficit >= f * (bound - m0))

    def fit_gp(self, memory: TrialMemory, plugin: bool | None = None):
        """The global step's GP over the past policies' mean returns (:meth:`policy_means`), in the search box
        (:func:`~isps_ros.surrogate.search_box`, widened to hold every past policy).

        Returns the fitted :class:`~isps_ros.surrogate.PolicyGP`, the policies' thetas (J, n), means (J,) and
        standard errors (J,), and the generator, ``[seed, J]``, that fitted it and that the step goes on using.
        ``plugin`` replaces the config's ``gp_plugin``.  Asked again for the same policies' means (the escape's
        search after the region's, in one proposal), it returns the same GP and a generator in the state the fit
        left, without fitting again: the same numbers as a second fit, at a fraction of its cost.
        """
        cfg = self.config
        thetas, means, sems = self.policy_means(memory)
        plugin = cfg.gp_plugin if plugin is None else bool(plugin)
        upper = return_upper_bound(memory.testbed) if cfg.gp_clip_to_bound else None
        key = (memory.testbed, plugin, upper, thetas.shape, thetas.tobytes(), means.tobytes(), sems.tobytes())
        if self._gp_fit is not None and self._gp_fit[0] == key:
            _, gp, state = self._gp_fit
            rng = np.random.default_rng([self.seed, len(thetas)])
            rng.bit_generator.state = state  # where the fit left it
            return gp, thetas, means, sems, rng
        low, high = search_box(cfg.box_scale, memory.testbed, thetas[0])
        low, high = np.minimum(low, thetas.min(axis=0)), np.maximum(high, thetas.max(axis=0))
        rng = np.random.default_rng([self.seed, len(thetas)])
        gp = PolicyGP(low, high).fit(thetas, means, sems, rng, plugin=plugin, upper=upper)
        self._gp_fit = (key, gp, rng.bit_generator.state)
        return gp, thetas, means, sems, rng

    def _global_step(self, memory: TrialMemory, region: float | None = None, plugin: bool | None = None):
        """Largest expected improvement under a GP over the policies' mean returns, near the incumbent.

        Returns the theta (n,) -- None when nothing in the region is safe (``gp_safe_fraction``)
        -- the GP's predicted mean return there, its expected
        improvement over the best mean so far (return units), and -- when a replication is
        pending (``gp_replicate``) and the incumbent has only one batch -- the incumbent's
        theta (n,) and its GP mean, else None.  ``region`` replaces the region's side (a fraction of
        the box), ``plugin`` the config's ``gp_plugin`` (plug-in EI; the escape passes
        ``gp_plugin or gp_escape_plugin``).
        """
        cfg = self.config
        gp, thetas, means, sems, rng = self.fit_gp(memory, plugin)
        low, high = gp.low, gp.high
        gp_means = gp.predict(thetas)[0]
        b = incumbent_index(gp_means, means, sems, cfg.tr_z)
        incumbent = thetas[b]
        half = 0.5 * (self.region if region is None else region) * (high - low)
        safe = None
        bound = return_upper_bound(memory.testbed)
        if cfg.gp_safe_fraction and bound is not None:
            m0, s0 = gp.predict(thetas[0])
            ref = m0[0] - (cfg.tr_z * s0[0] if cfg.gp_safe_reference == "lower_bound" else 0.0)
            safe = (float(ref - cfg.gp_safe_fraction * max(bound - m0[0], 0.0)), cfg.tr_z)
        theta = gp.maximise_ei(rng, box=(np.maximum(low, incumbent - half), np.minimum(high, incumbent + half)),
                               safe=safe)
        if theta is None:  # nothing safe in the region: no step (a pending replication waits for the next one)
            return None, float("nan"), 0.0, None
        cap = np.inf if gp.upper is None else bound  # gp_clip_to_bound: no prediction above the bound
        rep = None
        if self._replicate and int(np.sum(np.all(thetas == incumbent, axis=1))) == 1:
            rep = (np.array(incumbent), float(min(gp_means[b], cap)))
        return (theta, float(min(gp.predict(theta)[0][0], cap)), float(gp.sd * gp.expected_improvement(theta[None])[0]),
                rep)


def covered_value(u_hat: np.ndarray, coverage: np.ndarray, fill: float) -> np.ndarray:
    """U_cov = c~ U_hat + (1 - c~) F, c~ = min(1, coverage): U_hat with the share of the policy's trajectories the
    memory does not cover counted at the return F (shapes (K,); :meth:`TrustRegionISPSLearner.covered_bound`)."""
    c = np.minimum(coverage, 1.0)
    return c * u_hat + (1.0 - c) * fill


def incumbent_index(predicted: np.ndarray, means: np.ndarray, sems: np.ndarray, z: float) -> int:
    """The past policy the GP step's region is centred on: the best GP mean, capped by the policy's own data.

    TuRBO centres on the best point; with noisy means that is the GP's posterior mean at the
    past policies (shape (J,)), but a GP that smooths over a noisy outlier can rank a policy
    whose own trials were bad first (LQR: an unstable gain, mean -31 +- 8.5 from its 10
    trials, predicted -0.13).  So each prediction is capped at the policy's own upper bound,
    ``means + z * sems`` (shapes (J,)), and the index of the largest capped value is returned.
    """
    return int(np.argmax(np.minimum(predicted, means + z * sems)))


__all__ = ["ISPSConfig", "TrustRegionISPSLearner", "PessimisticSearch", "covered_value", "incumbent_index"]
