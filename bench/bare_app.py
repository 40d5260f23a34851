"""The yardsticks. /predict: a plain FastAPI endpoint that parses the same body as /predict and
returns a constant. /predict_raw: the same on a RawRoute, as the service's /predict is built, so
the difference to the service is the model's own work."""

from fastapi import APIRouter, FastAPI, Request, Response

from service.http.access import open_to_all
from service.http.inputs import parse_body
from service.http.raw import RawRoute
from service.http.schemas import PredictRequest, PredictResponse

app = FastAPI()
CONSTANT = PredictResponse(next_human=[0.0, 0.0], embedding_version=1, model_version="constant", region=None)


@app.post("/predict", response_model=PredictResponse)
async def predict(body: PredictRequest):
    return CONSTANT


raw = APIRouter(route_class=RawRoute)


@raw.post("/predict_raw", **open_to_all())
async def predict_raw(request: Request) -> Response:
    await parse_body(request, PredictRequest)
    return Response(CONSTANT.model_dump_json(), media_type="application/json")


app.include_router(raw)


@app.get("/readyz")
async def readyz():
    return {"status": "ready"}
