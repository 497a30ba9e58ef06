"""Who may use the page: the daemon's token, given once in the URL the daemon prints
(`/?token=...`), then kept by the browser in a cookie (HttpOnly, SameSite=Strict) that is
derived from the token rather than the token itself; scripts may send the token in an
`Authorization: token ...` header instead (as Jupyter's API takes it)."""
from __future__ import annotations

import hashlib
import hmac
import secrets
from http.cookies import CookieError, SimpleCookie


class Access:
    def __init__(self, token: str, port: int):
        if not token:
            raise ValueError("the web page needs a token")
        self._token = token.encode()
        # one cookie per port: cookies do not tell two daemons on one host apart by port
        self.cookie_name = f"rigd_web_{port}"
        # a secret of this start mixed in: a copied cookie dies with the daemon, not only with
        # the token (which outlives restarts in its file)
        self._cookie = hmac.new(self._token, b"rigd web session " + secrets.token_bytes(32),
                                hashlib.sha256).hexdigest().encode()

    def token_ok(self, given: str) -> bool:
        return hmac.compare_digest(given.encode(), self._token)

    def allowed(self, headers) -> bool:
        """The request carries the cookie, or the token in its Authorization header."""
        auth = headers.get("Authorization") or ""
        scheme, _, value = auth.partition(" ")
        if scheme.lower() in ("token", "bearer") and value and self.token_ok(value.strip()):
            return True
        try:
            jar = SimpleCookie(headers.get("Cookie") or "")
        except CookieError:
            return False
        morsel = jar.get(self.cookie_name)
        return morsel is not None and hmac.compare_digest(morsel.value.encode(), self._cookie)

    def set_cookie(self) -> str:
        """The Set-Cookie header's value for a browser that gave the right token."""
        return f"{self.cookie_name}={self._cookie.decode()}; Path=/; HttpOnly; SameSite=Strict"
