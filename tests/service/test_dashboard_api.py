"""The dashboard's query routes, after adapts and after a delete."""

import time

from tests.service.data import support_of
from tests.service.servers import until


def _adapt(client, small_dataset, user, source):
    assert client.post("/adapt", json={"user_id": user, "support": support_of(small_dataset, source)}).is_success


def _map_of(client, people: int) -> dict:
    """The map once its snapshot, rebuilt in a thread, holds `people`."""
    until(lambda: client.get("/dashboard/map").json()["people"] == people, timeout=10)
    return client.get("/dashboard/map").json()


def test_map_similarity_reports_and_summary_follow_adapts_and_deletes(make_client, small_dataset):
    client = make_client(snapshot_interval_s=0)
    for i in range(5):
        _adapt(client, small_dataset, f"p{i}", i)
    _adapt(client, small_dataset, "p0", 1)  # a second version, adapted on another person's data
    m = _map_of(client, 5)
    # The snapshot that holds p0's second version (it came from p1's data: p1 is its nearest).
    until(lambda: client.get("/users/p0/similar").json()["similar"][0]["user_id"] == "p1", timeout=10)
    assert m["people"] == 5 and {p["user_id"] for p in m["points"]} == {f"p{i}" for i in range(5)}
    assert 0 < m["explained_variance"][1] <= m["explained_variance"][0] <= 1
    near = client.get("/users/p0/similar", params={"k": 3}).json()["similar"]
    assert len(near) == 3 and "p0" not in [n["user_id"] for n in near]
    assert near == sorted(near, key=lambda n: n["distance"])
    # p0's second version came from p1's data: p1 should be its nearest person.
    assert near[0]["user_id"] == "p1" and near[0]["distance"] < near[-1]["distance"]
    reports = client.get("/users/p0/reports").json()
    assert [r["version"] for r in reports["reports"]] == [1, 2]
    r = reports["reports"][0]
    assert abs(r["gain"] - (1 - r["support_mse_after"] / r["support_mse_before"])) < 1e-12
    assert r["created_by"] == "operator"
    s = client.get("/dashboard/summary").json()
    assert s["people"] == 5 and s["versions"] == 6 and sum(d["adaptations"] for d in s["adaptations_per_day"]) == 6
    assert 0 < s["median_gain"] < 1

    assert client.delete("/users/p1").status_code == 204
    m = _map_of(client, 4)
    assert m["people"] == 4 and "p1" not in {p["user_id"] for p in m["points"]}
    near = client.get("/users/p0/similar", params={"k": 10}).json()["similar"]
    assert len(near) == 3 and "p1" not in [n["user_id"] for n in near]
    assert client.get("/users/p1/similar").status_code == 404
    assert client.get("/users/p1/reports").status_code == 404
    assert client.get("/users", params={"q": "p"}).json()["total"] == 4
    assert client.get("/users", params={"q": "3"}).json()["total"] == 1
    assert client.get("/users", params={"q": "%"}).json()["total"] == 0  # no wildcard


def test_the_page_is_plain_files_from_this_server(client):
    r = client.get("/dashboard")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    for asset in ("app.js", "style.css"):
        a = client.get(f"/dashboard/static/{asset}")
        assert a.status_code == 200 and "http://" not in a.text and "https://" not in a.text  # no CDN
    assert "https://" not in r.text and "http://" not in r.text


def test_the_previous_snapshot_is_served_until_the_interval_has_passed_and_says_its_age(make_client, small_dataset):
    client = make_client(snapshot_interval_s=1.5)
    _adapt(client, small_dataset, "a", 0)
    t0 = time.monotonic()
    seen = client.get("/dashboard/map").json()["people"]  # built at start-up, with nobody
    if time.monotonic() - t0 < 1.0:
        assert seen == 0
    early = client.get("/users/a/similar")  # not in the snapshot yet: found by their vector, its age said
    assert early.status_code == 200 and early.json()["similar"] == [] and early.json()["snapshot_age_s"] >= 0
    assert client.get("/users/nobody/similar").status_code == 404
    assert until(lambda: client.get("/dashboard/map").json()["people"] == 1, timeout=10) >= 0
    assert client.get("/users/a/similar").json()["similar"] == []


def test_a_map_of_more_people_than_its_points_is_an_even_sample(make_client, small_dataset):
    client = make_client(snapshot_interval_s=0, map_points=3)
    for i in range(7):
        _adapt(client, small_dataset, f"p{i}", i % 5)
    m = _map_of(client, 7)
    assert [p["user_id"] for p in m["points"]] == ["p0", "p3", "p6"]
