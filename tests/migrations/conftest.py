from tests.service.conftest import client, make_client, support  # noqa: F401
