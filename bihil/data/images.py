"""Decoding the dataset's camera frames (JPEG bytes in `frames/`): the embedding stage, the low level's
dataset and the evaluation's live frames all decode them here, the same way."""

from __future__ import annotations

import cv2
import numpy as np


class FrameDecodeError(ValueError):
    """Frames whose JPEG bytes cannot be decoded; `bad` lists (camera, frame_index, problem)."""

    def __init__(self, message: str, bad: list[tuple[str, int, str]]):
        super().__init__(message)
        self.bad = bad


def decode_jpeg(data: bytes) -> tuple[np.ndarray | None, str]:
    """RGB uint8 (H, W, 3), or None and why. A truncated JPEG is refused: OpenCV would decode it into a
    grey-filled image without an error, which would then be cached as if it were the frame."""
    if not data:
        return None, "empty"
    if data[:2] != b"\xff\xd8":
        return None, "not a JPEG (no start-of-image marker)"
    if data.rstrip(b"\0")[-2:] != b"\xff\xd9":
        return None, "truncated JPEG (no end-of-image marker)"
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if img is None or img.ndim != 3:
        return None, "undecodable JPEG"
    return np.ascontiguousarray(img[:, :, ::-1]), ""  # OpenCV decodes BGR; models expect RGB
