from tests.service.conftest import client, make_client, migrated_store, support  # noqa: F401
