"""CAVIA (Zintgraf et al. 2019): context parameters φ, initialized at zero, adapted by SGD, fed to
the network's middle layer; θ is meta-learned through the inner steps. It is ours without the
initialization network and without the bias-reduction term, one user per meta-update."""

from research.methods.ours import Ours


class CAVIA(Ours):
    name = "cavia"
    uses_init_net = False
    bias_reduction = False


class OursNoInit(Ours):
    """Ablation: φ starts at zero; the λ1 term goes with the initialization network."""

    name = "ours_no_ue_init"
    uses_init_net = False


class OursNoBiasReduction(Ours):
    """Ablation: one user per meta-update and no λ2 term."""

    name = "ours_no_bias_reduction"
    bias_reduction = False
