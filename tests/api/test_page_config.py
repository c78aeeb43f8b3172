"""``GET /page-config``: the settings the web page reads when it starts."""

from __future__ import annotations

TILES = "https://tiles.example.org/{z}/{x}/{y}.png"


def test_no_base_layer_by_default(client):
    r = client.get("/page-config")
    assert r.status_code == 200 and r.json() == {"map_tile_url": None}


def test_tile_url_setting_reaches_the_page(make_client):
    client = make_client(map_tile_url=TILES)
    r = client.get("/page-config")
    assert r.status_code == 200 and r.json() == {"map_tile_url": TILES}
    # Answered without an API key even where writes need one: the page asks before any key.
    keyed = make_client(map_tile_url=TILES, api_key="k", query_api_key="q")
    assert keyed.get("/page-config").json() == {"map_tile_url": TILES}
