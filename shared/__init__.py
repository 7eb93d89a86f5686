"""The AgentVLN common library: contracts, codecs, the skill framework, camera geometry, config."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("agentvln")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0.0.0+unknown"
