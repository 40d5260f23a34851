"""The yardstick: a FastAPI endpoint that parses the same body as /predict and returns a constant."""

from fastapi import FastAPI

from service.schemas import PredictRequest, PredictResponse

app = FastAPI()
CONSTANT = PredictResponse(next_human=[0.0, 0.0], embedding_version=1, model_version="constant")


@app.post("/predict", response_model=PredictResponse)
async def predict(body: PredictRequest):
    return CONSTANT
