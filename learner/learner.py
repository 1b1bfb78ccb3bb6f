"""The learner: forward passes, sampling, black-box tasks, REINFORCE update.

A plain class (no Ray, no wandb): the training driver feeds it pairs, ships its
tasks to a black box (in-process worker or Ray actors) and hands the results back.
The autograd graph of a step's samples is kept until its results return and is
released by :meth:`Learner.update`.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from common import sampling
from common.config import Config
from common.models.base import FeatureNet
from common.types import Pair, RolloutResult, RolloutTask
from learner import match_reward, ngransac_terms
from learner.optim import grad_norm, make_optimizer, trainable_parameters
from learner.policy import KeypointPolicy, clock
from learner.reinforce import reinforce_surrogate
from learner.samples import PairSample, Replay, make_task, sample_metrics
from learner.snr import RunningSNR, flat_group_grads


class Learner:
    """Samples key points and matches for pairs and applies the REINFORCE update.

    Args:
        config: the run's configuration.
        model: the feature network (on any device; moved to ``device``).
        ngransac: optional NG-RANSAC network (used with ``estimator.name=ngransac``).
        device: torch device for the networks and the sampling.
    """

    def __init__(
        self,
        config: Config,
        model: FeatureNet,
        device: torch.device | str = "cpu",
        ngransac: torch.nn.Module | None = None,
    ) -> None:
        self.config = config
        self.device = torch.device(device)
        self.model = model.to(self.device)
        self.ngransac = ngransac.to(self.device) if ngransac is not None else None
        tc = config.train
        for p in self.model.parameters():
            p.requires_grad_(tc.train_features)
        self.opt_features = (
            make_optimizer(
                trainable_parameters(self.model, tc.train_groups), tc, tc.lr_features
            )
            if tc.train_features
            else None
        )
        use_ng = self.ngransac is not None and tc.train_ngransac
        self.opt_ngransac = (
            make_optimizer(self.ngransac.parameters(), tc, tc.lr_ngransac)
            if use_ng
            else None
        )
        self.snr = (
            RunningSNR(tc.snr_beta)
            if tc.snr_beta > 0 and self.opt_features is not None
            else None
        )
        if self.ngransac is not None:
            for p in self.ngransac.parameters():
                p.requires_grad_(use_ng)
        self.generator = torch.Generator(device=self.device)
        self.generator.manual_seed(tc.seed)
        self.step = 0
        self.policy_version = 0
        self.timings = {"forward": 0.0, "sampling": 0.0}
        self.policy = KeypointPolicy(self.model, config.sampling, self.generator)

    # ----------------------------------------------------------------- sampling
    def sample(
        self,
        pairs: list[Pair],
        pair_ids: list[int] | None = None,
        graph: bool = True,
        step: int | None = None,
    ) -> tuple[list[PairSample], list[RolloutTask]]:
        """Forward the model on each pair and draw ``n_X * n_M`` runs per pair.

        ``graph=False`` keeps no autograd graph, only what was drawn (``replay``):
        for samples whose update comes after another one (the optimiser's step
        changes the weights in place, which a kept graph cannot survive).
        ``pair_ids`` (default ``0 .. B-1``) must be unique within the step: they
        key the results and seed the runs (the training loop passes positions in
        the step, never dataset indices, which a step may hold twice).
        ``step`` is the step the samples are for (seeds the runs), by default
        the coming one. ``self.timings`` then holds the seconds spent in the
        forward passes and in the rest (sampling, descriptors, MNN, tasks).
        """
        t0 = clock(self.device)
        self.policy.forward_seconds = 0.0
        self.model.train(self.opt_features is not None)
        pair_ids = pair_ids if pair_ids is not None else list(range(len(pairs)))
        if len(set(pair_ids)) != len(pair_ids):
            # Results come back keyed by (pair_id, run_id): a repeated id would
            # hand one sample's losses to both.
            raise ValueError(f"pair_ids must be unique within a step, got {pair_ids}")
        seed_step = self.step if step is None else step
        samples, tasks = [], []
        with torch.set_grad_enabled(graph and torch.is_grad_enabled()):
            for pair, pid in zip(pairs, pair_ids, strict=True):
                s, t = self._sample_pair(pair, pid, seed_step, keep_replay=not graph)
                samples.append(s)
                tasks.extend(t)
        forward = self.policy.forward_seconds
        total = clock(self.device) - t0
        self.timings = {"forward": forward, "sampling": total - forward}
        return samples, tasks

    def rebuild(self, sample: PairSample) -> PairSample:
        """``sample``'s log-probabilities (with graph) under the current weights:
        the same draws, a fresh forward pass."""
        r = sample.replay
        if r is None:
            return sample
        nM = self.config.sampling.match_samples
        images = (r.pair.image0, r.pair.image1)
        terms, descs = [], []
        for image, idx, support in zip(images, r.kpt_idx, r.support, strict=True):
            term, desc = self.policy.redraw(image, idx, support)  # (S, N), (S, N, D)
            terms.append(term)
            descs.append(desc)
        logp_matches, match_terms = [], []
        for x, ((i0, i1), draws) in enumerate(zip(r.mnn, r.draws, strict=True)):
            # The MNN list as drawn, with today's distances: the same formula as
            # mutual_nearest_neighbours, so unchanged weights give the same values.
            dist = sampling.match_distances(descs[0][x][i0], descs[1][x][i1])
            match_terms.append(sampling.match_log_prob(dist, draws, per_draw=True))
            logp_matches.append(match_terms[-1].sum(-1))
        log_weights: list[torch.Tensor | None] = []
        for (m0, m1, ratio), draws in zip(r.ngransac_inputs, r.draws, strict=True):
            weights = self._log_weights(r.pair, m0, m1, ratio, draws.cpu().numpy())
            log_weights += [None] * nM if weights is None else list(weights)
        surrogate = None
        if r.advantages is not None:
            kpt_adv, match_adv = r.advantages
            surrogate = match_reward.reward_surrogate(
                terms, kpt_adv, match_terms, match_adv
            )
        return dataclasses.replace(
            sample,
            logp_kpts=terms[0].sum(-1) + terms[1].sum(-1),
            logp_matches=torch.stack(logp_matches),  # (nX, nM)
            log_weights=log_weights,
            replay=None,
            reward_surrogate=surrogate,
        )

    def _sample_pair(
        self, pair: Pair, pair_id: int, seed_step: int, keep_replay: bool
    ) -> tuple[PairSample, list[RolloutTask]]:
        sc = self.config.sampling
        nX, nM = sc.keypoint_samples, sc.match_samples
        monitored = sc.monitor_samples or nX
        version = self.policy_version
        idx0, kpts0, desc0, terms0, sup0 = self.policy.draw(pair.image0, nX)
        idx1, kpts1, desc1, terms1, sup1 = self.policy.draw(pair.image1, nX)
        replay = (
            Replay(pair, [idx0, idx1], [], [], [], [sup0, sup1])
            if keep_replay
            else None
        )
        logp_matches, num_mnn, num_drawn, log_weights, tasks = [], [], [], [], []
        # reward=matches: per key-point sample, its MNN list and its draws' terms
        gt_lists, match_terms = [], []
        marginal = sc.reward == "matches" and sc.keypoint_credit == "marginal"
        for x in range(nX):
            # The marginal credit starts from the same similarities: built once.
            near = (
                sampling.nearest(desc0[x], desc1[x])
                if marginal and desc0[x].shape[0] and desc1[x].shape[0]
                else None
            )
            mnn = sampling.mutual_nearest_neighbours(
                desc0[x], desc1[x], kpts1[x], ratio=self.ngransac is not None, near=near
            )
            k = sampling.num_match_draws(len(mnn), sc.match_fraction)
            draws = sampling.sample_matches(mnn.dist, nM, k, self.generator)  # (nM, k)
            draw_terms = sampling.match_log_prob(mnn.dist, draws, per_draw=True)
            logp_matches.append(draw_terms.sum(-1))  # (nM,)
            num_mnn.append(len(mnn))
            num_drawn.append(k)
            m0 = kpts0[x][mnn.idx0].detach().cpu().numpy()  # (K, 2)
            m1 = kpts1[x][mnn.idx1].detach().cpu().numpy()
            if sc.reward == "matches":
                penalty, threshold = sc.false_match_penalty, sc.match_threshold
                losses = match_reward.list_losses(
                    pair, m0, m1, penalty, threshold, draws.device
                )
                drawn = (desc0[x], desc1[x]), (kpts0[x], kpts1[x])
                point_marginals = (
                    match_reward.marginal_losses(
                        pair, *drawn, mnn, losses, penalty, threshold, near
                    )
                    if marginal
                    else None
                )
                gt_lists.append((mnn, losses, draws, point_marginals))
                match_terms.append(draw_terms)
            ratio = None if mnn.ratio is None else mnn.ratio.cpu().numpy()
            draws_np = draws.cpu().numpy()
            weights = self._log_weights(pair, m0, m1, ratio, draws_np)
            if replay is not None:
                replay.mnn.append((mnn.idx0, mnn.idx1))
                replay.draws.append(draws)
                replay.ngransac_inputs.append((m0, m1, ratio))
            for m in range(nM):
                lw = weights[m] if weights is not None else None
                log_weights.append(lw)
                if x >= monitored:
                    continue
                sel, key = draws_np[m], (pair_id, x * nM + m)
                seed = self._task_seed(seed_step, *key)
                task = make_task(pair, key, m0[sel], m1[sel], lw, seed, version)
                tasks.append(task)
        advantages, surrogate = None, None
        if sc.reward == "matches":
            tc = self.config.train
            advantages = match_reward.advantages(
                gt_lists,
                (idx0.shape[1], idx1.shape[1]),
                # The control's permutation: its own stream, apart from the runs'.
                np.random.default_rng([tc.seed, seed_step, pair_id, 0x5EED])
                if tc.shuffle_losses
                else None,
                sc.keypoint_credit,
            )
            surrogate = match_reward.reward_surrogate(
                [terms0, terms1], advantages[0], match_terms, advantages[1]
            )
            if replay is not None:
                replay.advantages = advantages
        sample = PairSample(
            pair_id=pair_id,
            logp_kpts=terms0.sum(-1) + terms1.sum(-1),
            logp_matches=torch.stack(logp_matches),  # (nX, nM)
            num_mnn=num_mnn,
            num_drawn=num_drawn,
            num_distinct=(
                (sampling.num_distinct(idx0) + sampling.num_distinct(idx1)) / 2
            ).tolist(),
            log_weights=log_weights,
            replay=replay,
            reward_surrogate=surrogate,
        )
        return sample, tasks

    def _log_weights(
        self,
        pair: Pair,
        m0: np.ndarray,
        m1: np.ndarray,
        ratio: np.ndarray | None,
        draws: np.ndarray,
    ) -> torch.Tensor | None:
        """NG-RANSAC's log weights ``(n_M, k)`` of one key-point sample's runs,
        in training mode while its optimiser runs (``ngransac_terms``)."""
        return ngransac_terms.log_weights(
            self.ngransac, pair, m0, m1, ratio, draws, self.opt_ngransac is not None
        )

    def _task_seed(self, step: int, pair_id: int, run_id: int) -> int:
        ss = np.random.SeedSequence([self.config.train.seed, step, pair_id, run_id])
        return int(ss.generate_state(1)[0])

    # ------------------------------------------------------------------- update
    def update(
        self, samples: list[PairSample], results: list[RolloutResult]
    ) -> dict[str, float]:
        """One whole step: :meth:`backward` on all samples, then the optimiser."""
        self.zero_grad()
        metrics = self.backward(samples, results)
        metrics.update(self.optimizer_step())
        return metrics

    def zero_grad(self) -> None:
        for opt in (self.opt_features, self.opt_ngransac):
            if opt is not None:
                opt.zero_grad(set_to_none=True)

    def backward(
        self, samples: list[PairSample], results: list[RolloutResult]
    ) -> dict[str, float]:
        """Accumulate the REINFORCE gradient of some pairs and free their graphs.

        Per-pair estimates (means over the pair's runs) are summed over the batch, so
        micro-batches of a step may be backpropagated one by one as their results
        arrive. Results are matched by ``(pair_id, run_id)``, in any order.
        """
        sc = self.config.sampling
        nX, nM = sc.keypoint_samples, sc.match_samples
        by_key = {(r.pair_id, r.run_id): r for r in results}
        if len(by_key) != len(results):
            raise ValueError("results repeat a (pair_id, run_id): ids must be unique")
        total = torch.zeros((), device=self.device)
        for s in map(self.rebuild, samples):
            if s.reward_surrogate is not None and self.opt_ngransac is None:
                # The pose losses would weigh detached terms: no gradient, and
                # sampling.monitor_samples may have run only some of them.
                total = total + s.reward_surrogate
                continue
            runs = [by_key[(s.pair_id, i)] for i in range(nX * nM)]
            losses = torch.tensor(
                [r.loss for r in runs], dtype=torch.float32, device=self.device
            ).view(nX, nM)
            if sc.loss_cap is not None:
                # A pair whose runs all fail beyond the cap then gives no
                # advantage at all, instead of tens of degrees of RANSAC noise.
                losses = losses.clamp_max(sc.loss_cap)
            logp_hyps = (
                ngransac_terms.hypothesis_log_probs(
                    s.log_weights, runs, (nX, nM), self.device
                )
                if self.opt_ngransac is not None and s.log_weights
                else None
            )
            logp_kpts, logp_matches = s.logp_kpts, s.logp_matches
            if s.reward_surrogate is not None:
                # reward=matches weights the key-point and match terms by the
                # ground truth; the pose losses then train NG-RANSAC alone.
                logp_kpts, logp_matches = logp_kpts.detach(), logp_matches.detach()
                total = total + s.reward_surrogate
            total = total + reinforce_surrogate(
                losses,
                logp_kpts,
                logp_matches,
                logp_hyps,
                sc.baseline,
                sc.advantage_std_floor,
            )
        if total.requires_grad:
            total.backward()
        return {
            "learner/surrogate": float(total.detach()),
            **sample_metrics(samples, sc.num_keypoints),
        }

    def optimizer_step(self) -> dict[str, float]:
        """Apply the accumulated gradient; the policy version moves on by one."""
        metrics = {"learner/grad_norm_features": grad_norm(self.model)}
        if self.snr is not None:
            self.snr.update(flat_group_grads(self.model))
            metrics.update(self.snr.metrics())
        if self.ngransac is not None:
            metrics["learner/grad_norm_ngransac"] = grad_norm(self.ngransac)
        for opt in (self.opt_features, self.opt_ngransac):
            if opt is not None:
                opt.step()
        self.step += 1
        self.policy_version += 1
        if self.opt_features is not None:
            metrics["learner/lr_features"] = self.opt_features.param_groups[0]["lr"]
        if self.opt_ngransac is not None:
            metrics["learner/lr_ngransac"] = self.opt_ngransac.param_groups[0]["lr"]
        return metrics

    # -------------------------------------------------------------- checkpoints
    def state_dict(self) -> dict:
        return {
            "model": self.model.state_dict(),
            "ngransac": self.ngransac.state_dict() if self.ngransac else None,
            "opt_features": self.opt_features.state_dict()
            if self.opt_features
            else None,
            "opt_ngransac": self.opt_ngransac.state_dict()
            if self.opt_ngransac
            else None,
            "step": self.step,
            "policy_version": self.policy_version,
            "generator": self.generator.get_state(),
            "snr": self.snr.state_dict() if self.snr else None,
        }

    def load_state_dict(self, state: dict) -> None:
        self.model.load_state_dict(state["model"])
        if self.ngransac is not None and state.get("ngransac") is not None:
            self.ngransac.load_state_dict(state["ngransac"])
        if self.opt_features is not None and state.get("opt_features"):
            self.opt_features.load_state_dict(state["opt_features"])
        if self.opt_ngransac is not None and state.get("opt_ngransac"):
            self.opt_ngransac.load_state_dict(state["opt_ngransac"])
        self.step = int(state["step"])
        self.policy_version = int(state["policy_version"])
        self.generator.set_state(state["generator"].cpu())
        if self.snr is not None and state.get("snr"):
            self.snr.load_state_dict(state["snr"])
