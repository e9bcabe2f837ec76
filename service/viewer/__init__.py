"""The browser viewer: its page and vendored assets (``static/``) and the clips it can play."""
