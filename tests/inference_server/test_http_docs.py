"""``/docs`` and ``/redoc`` work offline: the pages name no other host, and their scripts and styles are served here."""

from __future__ import annotations

import importlib.resources
import re

import httpx
import pytest

from inference_server.service import InferenceService
from tests.inference_server.serving_helpers import settings, small_model
from tests.net_helpers import free_port

pytest.importorskip("fastapi_offline")
STATIC = importlib.resources.files("fastapi_offline") / "static"


@pytest.fixture(scope="module")
def base_url():
    svc = InferenceService(settings(free_port(), http=True, http_port=0, token="t0k"), model=small_model("bezier_no3d"))
    svc.start()
    yield f"http://127.0.0.1:{svc.http.port}"
    svc.stop()


def _refs(page: str) -> list[str]:
    return re.findall(r"""(?:src|href|url)\s*[=:]\s*["']([^"']+)["']""", page)


def test_docs_page_loads_swagger_ui_from_this_server_only(base_url):
    page = httpx.get(f"{base_url}/docs", timeout=30)
    assert page.status_code == 200 and "SwaggerUIBundle" in page.text
    refs = _refs(page.text)
    assert refs, page.text
    external = [r for r in refs if re.match(r"^(?:[a-z]+:)?//", r)]
    assert external == [], external  # no CDN: everything relative to this server
    for name in ("swagger-ui-bundle.js", "swagger-ui.css"):
        (ref,) = [r for r in refs if r.endswith(name)]
        got = httpx.get(f"{base_url}{ref}", timeout=30)
        assert got.status_code == 200
        assert got.content == (STATIC / name).read_bytes() and len(got.content) > 10_000
    spec_ref = next(r for r in refs if r.endswith("openapi.json"))
    spec = httpx.get(f"{base_url}{spec_ref}", timeout=30).json()
    assert "/v1/predict" in spec["paths"]
    # FastAPI writes OpenAPI 3.1, which Swagger UI 4 refuses to render ("does not specify a valid
    # version field"); the served bundle must know 3.1
    assert spec["openapi"].startswith("3.1")
    js = (STATIC / "swagger-ui-bundle.js").read_text(errors="replace")
    assert "isOAS31" in js


def test_redoc_page_is_local_too(base_url):
    page = httpx.get(f"{base_url}/redoc", timeout=30)
    assert page.status_code == 200 and "<redoc" in page.text
    refs = _refs(page.text)
    assert [r for r in refs if re.match(r"^(?:[a-z]+:)?//", r)] == [], refs
    (js,) = [r for r in refs if r.endswith("redoc.standalone.js")]
    got = httpx.get(f"{base_url}{js}", timeout=30)
    assert got.status_code == 200 and got.content == (STATIC / "redoc.standalone.js").read_bytes()
