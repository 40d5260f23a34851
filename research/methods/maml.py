"""MAML (Finn et al. 2017): adapt every weight of the network with a few SGD steps; the
meta-gradient flows through those steps (second order). ANIL (Raghu et al. 2020) adapts only the
last layer. Inner rates (train_adapt, adapt) come from config.config_for."""

from models.adaptation import mse
from research.methods.base import Method
from research.methods.functional import fine_tuned_prediction, live_params, predict_with, sgd_steps


class MAML(Method):
    name = "maml"
    uses_embedding = False

    def adapted_names(self, params: dict) -> list[str]:
        return list(params)

    def adapt(self, net, support, create_graph):
        """The training inner loop: SGD on the adapted weights, graph kept for the meta-gradient."""
        p, a = net.predictor, self.cfg.train_adapt
        params = live_params(p)
        return sgd_steps(p, params, self.adapted_names(params), support, a.steps, a.lr, create_graph)

    def meta_loss(self, net, support, query):
        # One user per meta-update: batches arrive as (1, B, ·).
        s, q = support.index(0), query.index(0)
        params = self.adapt(net, s, create_graph=True)
        loss = mse(predict_with(net.predictor, params, q), q.target).mean()
        return loss, {}

    def predict_adapted(self, net, support, query, user=None):
        p = net.predictor
        names = self.adapted_names(dict(p.named_parameters()))
        return fine_tuned_prediction(p, names, support, query, self.cfg.adapt.steps, self.cfg.adapt.lr)


class MAMLAtTrainingRate(MAML):
    """A diagnostic, not a row of Table I: MAML's models evaluated with their training inner rate
    (0.003) instead of the evaluation rate of the weight-adapting methods (0.01)."""

    name = "maml_at_training_rate"
    checkpoint_of = "maml"


class ANIL(MAML):
    name = "anil"

    def adapted_names(self, params):
        return [n for n in params if n.startswith("out.")]
