"""Everything a route reaches, made once by start-up (service/start/server.py) and held by the app as one
typed object: routes reach it through `ServicesDep` (service/http/deps.py), and the RawRoutes of
the hot path and the stream through `services(request)`, which costs no dependency resolution."""

from dataclasses import dataclass, field

from sqlalchemy import Engine
from sqlalchemy.orm import Session, sessionmaker
from starlette.requests import HTTPConnection

from service.domain.access import KeyRing
from service.domain.embedding_space import SpaceCache
from service.domain.feed import ChangeFeed
from service.domain.forecasting import Forecaster
from service.domain.live_books import Books
from service.domain.offload import Offload
from service.domain.quality import LiveQuality
from service.domain.runtime import Runtime
from service.domain.users import Readapting
from service.http.inputs import InputContract
from service.http.tasks import Context
from service.settings import Settings


@dataclass(frozen=True, eq=False)
class Services:
    settings: Settings
    contract: InputContract  # what a request body may hold (widths, counts, ranges)
    schema_head: str  # the store schema this code needs
    stream_origins: frozenset[str]  # browser origins whose pages may open the stream
    runtime: Runtime  # the models and every person's folded vector
    engine: Engine
    read_sessions: sessionmaker[Session]
    write_sessions: sessionmaker[Session]
    keys: KeyRing
    quality: LiveQuality  # this process's live books
    books: Books  # every process's live summaries
    feed: ChangeFeed
    embedding_space: SpaceCache  # the dashboard's snapshot
    offload: Offload[Context]  # work off the serving thread: the adapt processes (or threads), service/http/tasks.py
    readapting: Readapting  # the re-adaptation use case (the route's and the drift policy's)
    rollouts: Offload[Forecaster | None]  # forecasts: their own processes (or threads), service/domain/forecasting.py
    streams_by_key: dict[str, int] = field(default_factory=dict)  # key name → streams open


def services(request: HTTPConnection) -> Services:
    """A request's (or a WebSocket's) services."""
    return request.app.state.services
