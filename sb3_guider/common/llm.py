"""
One OpenAI-compatible chat-completions endpoint, shared by the LLM roles (the PGM's teacher, the evolution's operator).

Works with OpenAI, Ollama (``http://localhost:11434/v1``), vLLM and the llama.cpp server: only ``base_url``, ``model``
and the API key change. Retries are the ``openai`` client's own (``max_retries``: timeouts, connection errors,
408/409/429/5xx, with its exponential backoff from 0.5 s up to 8 s with jitter, or the server's ``Retry-After``); any
other error is final at once. A request never raises for an error the endpoint answered with: it returns the error
text, so a caller records a failure instead of guessing. An endpoint where nothing listens is fatal: a connection
error before the endpoint ever answered raises :class:`LLMEndpointError` (after the client's retries, a few seconds).
"""

from __future__ import annotations

from typing import Any


class LLMEndpointError(ConnectionError):
    """The chat-completions endpoint cannot be reached (nothing listens, wrong host): no request can succeed."""


class ChatEndpoint:
    """
    Chat completions from one endpoint and model, with the ``openai`` client's retries.

    :param model: Model name on the endpoint (``"gpt-4o-mini"``, ``"qwen2.5:7b"``...).
    :param base_url: OpenAI-compatible base URL (``None``: the ``openai`` default, api.openai.com).
    :param api_key: The API key (local servers accept any value; ``None``: a placeholder).
    :param timeout: Per-request timeout (s).
    :param max_retries: Retries after a timeout, connection error, 408, 409, 429 or 5xx.
    :param client: An ``openai.OpenAI``-like client (custom transports, tests); built from the settings if ``None``
        (then ``max_retries`` is the client's; a given client keeps its own).
    """

    def __init__(
        self,
        model: str,
        base_url: str | None = None,
        api_key: str | None = None,
        timeout: float = 60.0,
        max_retries: int = 3,
        client: Any = None,
    ) -> None:
        if max_retries < 0 or timeout <= 0:
            raise ValueError(f"max_retries must be >= 0 and timeout > 0, got {max_retries} and {timeout}")
        self.model, self.base_url, self.max_retries = model, base_url, max_retries
        if client is None:
            import openai  # optional dependency (extra "llm")

            client = openai.OpenAI(base_url=base_url, api_key=api_key or "no-key", timeout=timeout, max_retries=max_retries)
        self.client = client
        self.answered = False  # whether the endpoint ever answered (then a connection error is one request's failure)

    def complete(self, messages: list[dict[str, str]], **sampling: Any) -> tuple[str | None, str]:
        """
        One completion.

        :param messages: The chat messages.
        :param sampling: Passed to ``chat.completions.create`` (``temperature``, ``max_tokens``...).
        :return: ``(content, "")``, or ``(None, error)`` for an error the endpoint answered with or a timeout.
        :raises LLMEndpointError: On a connection error before the endpoint ever answered.
        """
        import openai

        attempts = f"after {self.max_retries + 1} attempts"
        try:
            reply = self.client.chat.completions.create(model=self.model, messages=messages, **sampling)
            content = reply.choices[0].message.content
        except openai.APITimeoutError:
            return None, f"timeout ({attempts})"
        except openai.APIConnectionError as exc:
            cause = f": {exc.__cause__}" if exc.__cause__ is not None else ""
            if not self.answered:
                url = self.base_url or "the openai default endpoint"
                raise LLMEndpointError(
                    f"cannot reach the LLM endpoint {url} ({type(exc).__name__}{cause}, {attempts}); "
                    "is the server running at that address (--llm-base-url)?"
                ) from exc
            return None, f"{type(exc).__name__}{cause} ({attempts})"
        except openai.APIStatusError as exc:
            self.answered = True  # it is there, it said no
            retried = f" ({attempts})" if exc.status_code in (408, 409, 429) or exc.status_code >= 500 else ""
            return None, f"{type(exc).__name__}: {exc.status_code} {exc}{retried}"
        except openai.APIError as exc:  # anything else the API raises: asking again will not help
            return None, f"{type(exc).__name__}: {exc}".strip()
        except (AttributeError, IndexError, TypeError) as exc:  # a reply without choices or message
            self.answered = True
            return None, f"malformed reply ({type(exc).__name__}: {exc})"
        self.answered = True
        return content or "", ""
