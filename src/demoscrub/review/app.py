"""The review page's web shell: a Starlette app over a :class:`ReviewSession`.

Nothing here reads a path from a request: the page, two static files read at start, and the
pictures and descriptions of items named by their position in the ranking. Ids and column names
reach the page through jinja2's autoescaping and the script's ``textContent``, never as markup.
"""

from __future__ import annotations

import hmac
import ipaddress
import json
import socket
from http.cookies import SimpleCookie
from importlib import resources
from urllib.parse import parse_qs

from jinja2 import Environment, FileSystemLoader, select_autoescape
from markupsafe import Markup
from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.datastructures import Headers
from starlette.requests import Request
from starlette.responses import HTMLResponse, JSONResponse, PlainTextResponse, Response
from starlette.routing import Route

from demoscrub.data.decisions import VERDICTS
from demoscrub.review.session import ReviewSession

TOKEN_COOKIE = "demoscrub_review_token"
TOKEN_HEADER = "x-demoscrub-token"
LOOPBACK_NAMES = ("127.0.0.1", "localhost", "::1", "[::1]")
STATIC_TYPES = {".js": "text/javascript; charset=utf-8", ".css": "text/css; charset=utf-8"}
STATIC_FILES = ("review.js", "review.css")
# The page must not be framed or load anything from elsewhere; data never becomes a script.
SECURITY_HEADERS = [
    (b"content-security-policy",
     b"default-src 'self'; img-src 'self'; script-src 'self'; style-src 'self'; "
     b"frame-ancestors 'none'"),
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"),
]


def is_loopback(host: str) -> bool:
    """Whether binding ``host`` serves only this machine."""
    if host in LOOPBACK_NAMES:
        return True
    try:
        infos = socket.getaddrinfo(host, None)
    except OSError:
        return False
    return all(ipaddress.ip_address(info[4][0]).is_loopback for info in infos)


class Guard:
    """ASGI middleware refusing what the page never sends.

    With a ``token`` (a bind beyond loopback) every request must carry it, as ``?token=``, the
    cookie set after the first such request, or the header; without one (loopback) the Host
    header must name this machine, so that a web page elsewhere cannot reach the server through
    a name that resolves to it. A change (POST) must be JSON from this origin: a form on another
    site cannot send one."""

    def __init__(self, app, token: str | None) -> None:
        self.app, self.token = app, token

    async def __call__(self, scope, receive, send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        headers = Headers(scope=scope)
        refusal = self._refusal(scope, headers)
        if refusal is not None:
            await PlainTextResponse(refusal[1], status_code=refusal[0])(scope, receive, send)
            return
        given = parse_qs(scope.get("query_string", b"").decode()).get("token", [None])[0]

        async def send_with_headers(message) -> None:
            if message["type"] == "http.response.start":
                extra = list(SECURITY_HEADERS)
                if self.token and given:
                    extra.append((b"set-cookie", (
                        f"{TOKEN_COOKIE}={self.token}; HttpOnly; SameSite=Strict; Path=/"
                    ).encode()))
                message = {**message, "headers": [*message.get("headers", []), *extra]}
            await send(message)

        await self.app(scope, receive, send_with_headers)

    def _refusal(self, scope, headers: Headers) -> tuple[int, str] | None:
        host = headers.get("host", "")
        if self.token is None:
            name = host.rsplit(":", 1)[0] if not host.endswith("]") else host
            if name not in LOOPBACK_NAMES:
                return 400, f"unknown host {host!r}: this review is served on 127.0.0.1 only"
        elif not self._has_token(scope, headers):
            return 403, "forbidden: open the address with the token demoscrub review printed"
        if scope["method"] not in ("GET", "HEAD"):
            content_type = headers.get("content-type", "").split(";")[0].strip()
            origin = headers.get("origin")
            if content_type != "application/json":
                return 415, "changes are sent as application/json"
            if origin is not None and origin.split("://", 1)[-1] != host:
                return 403, f"forbidden: a change from another origin ({origin})"
        return None

    def _has_token(self, scope, headers: Headers) -> bool:
        query = parse_qs(scope.get("query_string", b"").decode()).get("token", [])
        cookie = SimpleCookie()
        try:
            cookie.load(headers.get("cookie", ""))
        except Exception:  # a malformed cookie header carries no token
            cookie = SimpleCookie()
        candidates = [*query, headers.get(TOKEN_HEADER, "")]
        if TOKEN_COOKIE in cookie:
            candidates.append(cookie[TOKEN_COOKIE].value)
        return any(hmac.compare_digest(c.encode(), self.token.encode()) for c in candidates if c)


def _templates() -> Environment:
    folder = resources.files("demoscrub.review") / "templates"
    return Environment(
        loader=FileSystemLoader(str(folder)),
        autoescape=select_autoescape(default=True, default_for_string=True),
        trim_blocks=True,
        lstrip_blocks=True,
    )


def _static() -> dict[str, tuple[bytes, str]]:
    folder = resources.files("demoscrub.review") / "static"
    return {
        name: ((folder / name).read_bytes(), STATIC_TYPES["." + name.rsplit(".", 1)[1]])
        for name in STATIC_FILES
    }


def create_app(session: ReviewSession, token: str | None = None) -> Guard:
    """The review app; ``token`` (for a bind beyond loopback) must come with every request."""
    templates = _templates()
    page = templates.get_template("review.html")
    static = _static()
    review = session.review
    positions = review.index_of()
    # The list is most of the page and never changes: rendered (and escaped) once; the verdicts
    # travel beside it as JSON.
    rows = Markup(templates.get_template("items.html").render(items=review.items))

    def index(request: Request) -> HTMLResponse:
        verdicts = session.store.verdicts()
        html = page.render(
            review=review,
            rows=rows,
            verdicts={positions[key]: verdict for key, verdict in verdicts.items()},
            sources=session.sources,
            reviewed=len(verdicts),
        )
        return HTMLResponse(html, headers={"cache-control": "no-store"})

    def static_file(request: Request) -> Response:
        name = request.path_params["name"]
        if name not in static:
            return PlainTextResponse("not found", status_code=404)
        body, media_type = static[name]
        return Response(body, media_type=media_type)

    def picture(request: Request) -> Response:
        index, name = request.path_params["index"], request.path_params["name"]
        kind, _, suffix = name.partition(".")
        if suffix != "png":
            return PlainTextResponse("not found", status_code=404)
        try:
            body = session.pictures.png(index, kind)
        except KeyError:
            return PlainTextResponse("not found", status_code=404)
        return Response(body, media_type="image/png", headers={"cache-control": "max-age=3600"})

    def item(request: Request) -> JSONResponse:
        try:
            return JSONResponse(session.item(request.path_params["index"]))
        except IndexError:
            return JSONResponse({"error": "no such item"}, status_code=404)

    async def decide(request: Request) -> JSONResponse:
        body = await _json(request)
        index, decision = body.get("index"), body.get("decision")
        if not isinstance(index, int) or not 0 <= index < len(review.items):
            return JSONResponse({"error": "no such item"}, status_code=404)
        if decision not in VERDICTS:
            return JSONResponse({"error": "decision is keep or remove"}, status_code=400)
        chosen = review.items[index]
        await run_in_threadpool(session.store.decide, chosen.key, decision, chosen.score)
        return JSONResponse({"index": index, "decision": decision, **session.progress()})

    async def undo(request: Request) -> JSONResponse:
        await _json(request)
        key = await run_in_threadpool(session.store.undo)
        if key is None:
            return JSONResponse({"index": None, **session.progress()})
        index = positions[key]
        decision = session.store.verdicts().get(key, "")
        return JSONResponse({"index": index, "decision": decision, **session.progress()})

    def no_icon(request: Request) -> Response:
        return Response(status_code=204)

    routes = [
        Route("/", index),
        Route("/favicon.ico", no_icon),
        Route("/static/{name}", static_file),
        Route("/picture/{index:int}/{name}", picture),
        Route("/api/item/{index:int}", item),
        Route("/api/decide", decide, methods=["POST"]),
        Route("/api/undo", undo, methods=["POST"]),
    ]
    return Guard(Starlette(routes=routes), token)


async def _json(request: Request) -> dict:
    try:
        body = json.loads(await request.body() or b"{}")
    except ValueError:
        return {}
    return body if isinstance(body, dict) else {}
