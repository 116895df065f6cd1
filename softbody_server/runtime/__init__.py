"""The simulation runtime: the loop thread, frames, subscriptions and commands.

No viser, no websockets: every endpoint (the browser viewer, the native endpoint, the client's
``--local`` mode) is built on this package.
"""
