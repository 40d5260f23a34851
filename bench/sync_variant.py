"""The service plus /predict_sync: the same work as /predict in a sync handler (thread pool), to
measure which handler style the hot path should use."""

from service.app import create_app
from service.deps import RuntimeDep
from service.schemas import PredictRequest, PredictResponse

app = create_app()


@app.post("/predict_sync", response_model=PredictResponse)
def predict_sync(body: PredictRequest, runtime: RuntimeDep):
    rows = {k: runtime.rows(k, getattr(body, k), k, single=True) for k in ("state", "robot", "human")}
    nxt, user = runtime.predict(body.user_id, rows["state"], rows["robot"], rows["human"])
    return PredictResponse(
        next_human=nxt.tolist(), embedding_version=user.embedding_version, model_version=user.model_version
    )
