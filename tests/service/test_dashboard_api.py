"""The dashboard's query routes, after adapts and after a delete."""

from tests.service.conftest import support_of


def _adapt(client, small_dataset, user, source):
    assert client.post("/adapt", json={"user_id": user, "support": support_of(small_dataset, source)}).is_success


def test_map_similarity_reports_and_summary_follow_adapts_and_deletes(client, small_dataset):
    for i in range(5):
        _adapt(client, small_dataset, f"p{i}", i)
    _adapt(client, small_dataset, "p0", 1)  # a second version, adapted on another person's data
    m = client.get("/dashboard/map").json()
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
    m = client.get("/dashboard/map").json()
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
