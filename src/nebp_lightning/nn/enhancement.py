"""Neural enhancement of the BP messages (paper Sec. III-C).

Legacy side. The paper normalises q over (a^i, r^i, x^i) and enhances q_s(x, 1, a^i = j) by
C^{ij} = f_omega^j + relu(f_rho^{ij}) / beta_hat^{ij}, with beta_hat^{ij} = beta_i(j) / sum_j' beta_i(j').
Re-computing beta from the enhanced q_s (eq. DA_beta) gives, up to a per-row factor that the data
association ignores,
    beta_enh_i(0) = beta_hat_i(0),
    beta_enh_i(j) = C^{ij} beta_hat_i(j) = f_omega^j beta_hat_i(j) + relu(f_rho^{ij}),   j >= 1,
and the right-hand form is what is computed (no division, finite where beta_hat is 0).

New-PO side. With C_j = mu_u int f_u(x) f(z_j | x) dx / (mu_FA f_FA(z_j)) the new-object evidence, the
factor v (Meyer et al. 2018) integrates to
    int v(x, 1, b = 0) dx = C_j,   int v(x, 1, b = i) dx = 0,   int v(x, 0, b) dx = 1 for every b,
so xi^j(b = 0) = 1 + C_j and xi^j(b = i) = 1, and the tracker passes xi = xi^j(0) / xi^j(i) = 1 + C_j.
v_s divides v by one constant N_j = sum_b sum_r int v = (1 + C_j) + I, the same for every b, so it leaves
the ratio unchanged. Scaling v_s(x, 1, b = 0) by f_omega^j turns xi^j(0) into (1 + f_omega^j C_j) / N_j and
leaves xi^j(i) = 1 / N_j, hence
    xi_enh = 1 + f_omega (xi - 1),
computed as xi + (f_omega - 1)(xi - 1) so that f_omega = 1 returns xi bit for bit.

The false-alarm coefficient as a likelihood ratio (model.networks.false_alarm.form=likelihood_ratio, not in
the paper). D_Far trained with L_F (eqs. L_F1, L_F2) on detector features y_j converges pointwise to
f = p_1(y) / (p_1(y) + u p_0(y)), with p_1, p_0 the feature densities of object-originated detections and
of false alarms (each term of L_F is normalised by its class count), so
    LR_j = u f_omega^j / (1 - f_omega^j) = u exp(logit_j) = p_1(y_j) / p_0(y_j).
If y_j is independent of z_j given the origin of the detection, Bayes' rule multiplies the ratio of
object-originated to false-alarm likelihood of measurement j by LR_j: q(x, 1, a = j) / (mu_FA f_FA(z_j)) on the
legacy side and C_j on the new-PO side, i.e. exactly the formulas above with LR_j in place of f_omega^j.
LR_j > 1 also strengthens a detection the features vouch for, where f_omega <= 1 can only weaken.
"""

from __future__ import annotations

import math

import torch

FALSE_ALARM_FORMS = ("coefficient", "likelihood_ratio")
_MAX_LOG_RATIO = 20.0  # |log LR| clamp: beyond e^20 the association is decided either way


def normalise_beta(beta: torch.Tensor) -> torch.Tensor:
    """beta_hat = beta / beta.sum over a^i, row by row; an all-zero row stays zero."""
    total = beta.sum(dim=1, keepdim=True)
    return beta / torch.where(total > 0, total, torch.ones_like(total))


def _check(beta: torch.Tensor, xi: torch.Tensor | None, f_rho: torch.Tensor, f_omega: torch.Tensor,
           pair_mask: torch.Tensor | None) -> torch.Tensor:
    """Check the shapes against beta [I, J+1]; return pair_mask (all True when None)."""
    if beta.dim() != 2 or beta.shape[1] < 1:
        raise ValueError(f"beta must have shape [I, J+1], got {list(beta.shape)}")
    i, j = beta.shape[0], beta.shape[1] - 1
    for name, value, shape in (("xi", xi, (j,)), ("f_rho", f_rho, (i, j)), ("f_omega", f_omega, (j,))):
        if value is not None and value.shape != shape:
            raise ValueError(f"{name} must have shape {list(shape)} for beta of shape {list(beta.shape)}, "
                             f"got {list(value.shape)}")
    if pair_mask is None:
        return torch.ones(i, j, dtype=torch.bool, device=beta.device)
    if pair_mask.shape != (i, j) or pair_mask.dtype != torch.bool:
        raise ValueError(f"pair_mask must be a bool tensor of shape [{i}, {j}], got {pair_mask.dtype} "
                         f"{list(pair_mask.shape)}")
    return pair_mask


def enhance_messages(beta: torch.Tensor, xi: torch.Tensor, f_rho: torch.Tensor, f_omega: torch.Tensor,
                     pair_mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """The enhanced messages (beta_enh [I, J+1], xi_enh [J]) of Sec. III-C (derivation in the module doc).

    beta [I, J+1] (column 0: a^i = 0), xi [J] (ratio >= 1), f_rho [I, J], f_omega [J]; pair_mask [I, J]
    bool marks the pairs inside the gate (default all): outside it relu(f_rho) does not contribute, so a
    gated-out pair (beta = 0) keeps beta_enh = 0. Results have beta's dtype; differentiable in every input.
    """
    mask = _check(beta, xi, f_rho, f_omega, pair_mask)
    f_rho, f_omega = f_rho.to(beta.dtype), f_omega.to(beta.dtype)
    beta_hat = normalise_beta(beta)
    legacy = f_omega * beta_hat[:, 1:] + torch.relu(f_rho) * mask
    beta_enh = torch.cat([beta_hat[:, :1], legacy], dim=1)
    xi = xi.to(beta.dtype)
    xi_enh = xi + (f_omega - 1.0) * (xi - 1.0)
    return beta_enh, xi_enh


def false_alarm_likelihood_ratio(logit: torch.Tensor, u: float) -> torch.Tensor:
    """LR_j = u exp(logit_j) (module docstring) from D_Far's pre-sigmoid output, |log LR| clamped at 20."""
    if not 0.0 < float(u) <= 1.0:
        raise ValueError(f"the likelihood-ratio form of f_omega needs u in (0, 1], got {u!r}")
    return torch.exp((logit + math.log(float(u))).clamp(-_MAX_LOG_RATIO, _MAX_LOG_RATIO))


def enhancement_factor(beta: torch.Tensor, f_rho: torch.Tensor, f_omega: torch.Tensor,
                       pair_mask: torch.Tensor | None = None) -> torch.Tensor:
    """C^{ij} = f_omega^j + relu(f_rho^{ij}) / beta_hat^{ij} [I, J], for inspection and logging.

    Where beta_hat^{ij} = 0 the factor is f_omega^j if relu(f_rho^{ij}) contributes nothing there, else +inf.
    """
    mask = _check(beta, None, f_rho, f_omega, pair_mask)
    f_rho, f_omega = f_rho.to(beta.dtype), f_omega.to(beta.dtype)
    beta_hat = normalise_beta(beta)[:, 1:]
    boost = torch.relu(f_rho) * mask
    positive = beta_hat > 0
    ratio = boost / torch.where(positive, beta_hat, torch.ones_like(beta_hat))
    ratio = torch.where(positive | (boost == 0), ratio, torch.full_like(ratio, float("inf")))
    return f_omega + ratio
