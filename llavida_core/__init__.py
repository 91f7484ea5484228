"""llavida: vision-language models as trajectory planners (the LLaViDA recipe)."""

__version__ = "0.1.0"
