"""``/docs`` works offline: Swagger UI's page names no other host, and its script and style are served here."""

from __future__ import annotations

import re
from pathlib import Path

import httpx
import pytest

from inference_server.service import InferenceService
from tests.inference_server.serving_helpers import settings, small_model
from tests.launcher.predict_helpers import free_port

bundle = pytest.importorskip("swagger_ui_bundle")


@pytest.fixture(scope="module")
def base_url():
    svc = InferenceService(settings(free_port(), http=True, http_port=0, token="t0k"), model=small_model("bezier_no3d"))
    svc.start()
    yield f"http://127.0.0.1:{svc.http.port}"
    svc.stop()


def test_docs_page_loads_swagger_ui_from_this_server_only(base_url):
    page = httpx.get(f"{base_url}/docs", timeout=30)
    assert page.status_code == 200 and "SwaggerUIBundle" in page.text
    refs = re.findall(r"""(?:src|href|url)\s*[=:]\s*["']([^"']+)["']""", page.text)
    assert refs, page.text
    external = [r for r in refs if re.match(r"^(?:[a-z]+:)?//", r)]
    assert external == [], external  # no CDN: everything relative to this server
    local = Path(bundle.swagger_ui_path)
    for name in ("swagger-ui-bundle.js", "swagger-ui.css"):
        (ref,) = [r for r in refs if r.endswith(name)]
        got = httpx.get(f"{base_url}{ref}", timeout=30)
        assert got.status_code == 200
        assert got.content == (local / name).read_bytes() and len(got.content) > 10_000
    spec = next(r for r in refs if r.endswith("openapi.json"))
    assert "/v1/predict" in httpx.get(f"{base_url}{spec}", timeout=30).json()["paths"]
    assert httpx.get(f"{base_url}/redoc", timeout=30).status_code == 404  # ReDoc would need a CDN
