"""The VLM server, and stage 2, object listing, which asks it."""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from prose.config.base import ConfigModel


class VLMConfig(ConfigModel):
    """The VLM server used by listing and correspondence (``prose.models.vlm``): any OpenAI-compatible
    ``/v1/chat/completions`` endpoint. The API key is read from the environment variable named
    by ``api_key_env`` and never stored or logged."""

    endpoint: str = Field(
        "default",
        pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]{0,63}$",
        description="The service: name of the deployment's VLM endpoint to ask (PROSE_VLM_ENDPOINTS; the workers set "
        "base_url, model and api_key_env from it). A request chooses a name, never a URL. Unused by prose register.",
    )
    base_url: str = Field("http://127.0.0.1:8000/v1", description="Server base URL, up to and including /v1.")
    model: str = Field("Qwen/Qwen3-VL-8B-Instruct", description="Model name sent in every request.")
    api_key_env: str = Field(
        "PROSE_VLM_API_KEY", description="Environment variable holding the API key (unset: no Authorization header)."
    )
    connect_timeout_s: float = Field(5.0, gt=0, description="TCP connect timeout per attempt.")
    timeout_s: float = Field(120.0, gt=0, description="Whole-request timeout per attempt.")
    max_concurrency: int = Field(
        256,
        ge=1,
        description="Most requests in flight at once (per client); the rest wait in the client. 256 is vLLM's default "
        "batch (max_num_seqs), so a vLLM server runs every request it is sent at once; with n candidate "
        "pairs beyond the cap, verification takes about ceil(n / this) latencies per question. Lower it "
        "for a server that rate-limits (429s are retried, honouring Retry-After).",
    )
    max_retries: int = Field(
        4, ge=0, description="Retries after the first attempt, on connect errors, timeouts, 429 and 5xx."
    )
    backoff_s: float = Field(
        0.5, ge=0, description="First retry delay; doubles each retry, with full jitter, capped by backoff_max_s."
    )
    backoff_max_s: float = Field(
        20.0, ge=0, description="Longest delay between retries (a server's Retry-After is honoured up to this)."
    )
    image_long_side: int = Field(
        1024,
        ge=64,
        description="Images are shrunk so their long side is at most this many pixels before JPEG encoding.",
    )
    jpeg_quality: int = Field(88, ge=30, le=100, description="JPEG quality of attached images.")
    max_images_per_request: int = Field(
        8, ge=1, description="Most images in one request (the server's limit); listing batches frames to fit."
    )
    structured_output: Literal["auto", "json_schema", "off"] = Field(
        "auto",
        description="'json_schema' sends response_format with the query's schema; 'auto' does so and falls back to the "
        "plain-text path once the server rejects it; 'off' never sends it.",
    )
    disable_thinking: bool | None = Field(
        None,
        description="Thinking mode through chat_template_kwargs (Qwen3-style templates on vLLM / SGLang): True sends "
        "{enable_thinking: false} (method.md §5: non-thinking mode), False sends {enable_thinking: true}, None "
        "(default) sends no chat_template_kwargs, which hosted APIs reject. Whatever the setting, an answer that is "
        "all reasoning and no content is asked once more with {enable_thinking: false}.",
    )
    length_retry_max_tokens: int = Field(
        4096,
        ge=16,
        description="An answer cut off at its token budget (finish_reason 'length') is asked once more with 4 times "
        "the budget, at most this many tokens; cut off again, the query fails (never parsed as complete).",
    )
    temperature: float = Field(0.0, ge=0, description="Sampling temperature (0: deterministic answers).")


#: What the listing never keeps (method.md §2: people, pets and bare room structure); matched
#: against the normalised name and its head noun ("brick wall" is a wall, "black cat" a cat).
STRUCTURAL_CLASSES = (
    "wall",
    "floor",
    "ceiling",
    "ground",
    "room",
    "corner",
    "person",
    "man",
    "woman",
    "child",
    "pet",
    "dog",
    "cat",
    "shadow",
    "reflection",
)

#: Body parts (method.md §2: "skip people, hands"): removed only when they are a person's, the
#: bare part or the part with words that name nobody else ("left hand", "human arm", "hand of a
#: person"); the head noun of an object's name keeps it ("robotic arm", "chair leg").
BODY_PARTS = ("hand", "arm", "finger", "leg", "foot")


class ListingConfig(ConfigModel):
    """Stage 2: object listing by a VLM (``prose.stages.listing``), method.md §2."""

    backend: Literal["off", "vlm"] = Field(
        "off",
        description="'vlm' asks the vlm section's server for the object names of each capture; 'off' skips the stage "
        "(the geometric segmentation needs no names).",
    )
    frames: int = Field(16, ge=1, description="Frames sent per capture, in total (evenly spaced over the capture).")
    prefer_sharp: bool = Field(
        True,
        description="Send the sharpest frame (variance of the Laplacian) of each evenly spaced window instead of the "
        "window's evenly spaced frame.",
    )
    batch_size: int = Field(
        8, ge=1, description="Frames per request; the effective size is also bounded by vlm.max_images_per_request."
    )
    landmark_salience: bool = Field(
        True,
        description="Prompt addition 1: prefer medium-to-large scene-anchoring objects, still list small distinctive "
        "ones.",
    )
    static_rigid: bool = Field(True, description="Prompt addition 2: skip people, hands, pets and bare structure.")
    hallucination_guard: bool = Field(
        True,
        description="Prompt addition 3: no speculative variants or padding; fewer confident items beat many marginal "
        "ones.",
    )
    occlusion_recovery: bool = Field(
        True, description="Prompt addition 4: include objects seen briefly, partially, occluded or in poor light."
    )
    scene_prior: bool = Field(
        True,
        description="Prompt addition 5: decide the room type first, then include its typical objects that are visible.",
    )
    max_objects: int = Field(
        20, ge=1, description="Most names kept (asked for in the prompt and enforced after merging the batches)."
    )
    excluded_classes: tuple[str, ...] = Field(
        STRUCTURAL_CLASSES,
        description="Names removed from the list (singular, lower case), also as the head noun of a longer name: room "
        "structure, people and pets.",
    )
    excluded_body_parts: tuple[str, ...] = Field(
        BODY_PARTS,
        description="Body parts removed when they are a person's: the bare part, or with only words such as left, "
        "human, person's ('left hand'); an object named after a part stays ('robotic arm', 'chair leg').",
    )
    reask_unusable: int = Field(
        1,
        ge=0,
        description="Times a batch whose answer cannot be parsed (no list) is asked again; transport errors are the "
        "client's retries, and the client asks again itself after an answer cut off at its token budget or all "
        "reasoning.",
    )
    max_tokens: int = Field(512, ge=16, description="Answer length limit per request.")
