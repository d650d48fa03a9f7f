"""Floorplan images: PNG, JPEG or WebP only, recognised by their content, bounded in size.

The type a client declares is not trusted: the bytes must be an image of that type, and its
decoded size (width x height) must stay under a limit, so a small file cannot unpack into
gigabytes. SVG is refused outright: it is a document that can carry script.
"""

from __future__ import annotations

import io
import warnings

from app.errors import LocusError, TooLarge

#: Formats Pillow names -> the media type Locus serves the image with.
MEDIA_TYPES = {"PNG": "image/png", "JPEG": "image/jpeg", "WEBP": "image/webp"}
SUFFIXES = {"image/png": "png", "image/jpeg": "jpg", "image/webp": "webp"}
_SIGNATURES = {b"\x89PNG\r\n\x1a\n": "image/png", b"\xff\xd8\xff": "image/jpeg"}


def sniff(data: bytes) -> str | None:
    """The media type the bytes start like, if one Locus takes."""
    for signature, media in _SIGNATURES.items():
        if data.startswith(signature):
            return media
    if data[:4] == b"RIFF" and data[8:12] == b"WEBP":
        return "image/webp"
    return None


def check_image(data: bytes, *, declared: str | None, max_bytes: int, max_pixels: int, field: str = "body") -> str:
    """The image's media type, after checking it is a whole PNG, JPEG or WebP within the limits.

    ``declared``: the Content-Type given (None: take what the content is, as for a file)."""
    if not data:
        raise LocusError("empty image", field=field)
    if len(data) > max_bytes:
        raise TooLarge(f"image of {len(data)} bytes exceeds {max_bytes} (LOCUS_MAX_FLOORPLAN_BYTES)", field=field)
    media = sniff(data)
    if media is None:
        raise LocusError("not a PNG, JPEG or WebP image (SVG and other formats are refused)", status=415, field=field)
    if declared is not None and declared != media:
        raise LocusError(f"Content-Type says {declared!r} but the content is {media!r}", status=415, field=field)
    from PIL import Image

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", Image.DecompressionBombWarning)
            with Image.open(io.BytesIO(data)) as image:
                width, height = image.size
                if width * height > max_pixels:
                    raise TooLarge(f"image of {width} x {height} pixels exceeds {max_pixels} pixels "
                                   "(LOCUS_MAX_FLOORPLAN_PIXELS)", field=field)
                if MEDIA_TYPES.get(image.format) != media:
                    raise LocusError(f"not a valid {media} image", status=415, field=field)
                image.verify()
    except LocusError:
        raise
    except (Image.DecompressionBombError, Image.DecompressionBombWarning):
        raise TooLarge(f"image decodes to more than {max_pixels} pixels (LOCUS_MAX_FLOORPLAN_PIXELS)",
                       field=field) from None
    except Exception as error:  # Pillow raises many types for broken files
        reason = str(error).split(" <")[0] or type(error).__name__
        raise LocusError(f"not a valid {media} image ({reason})", status=415, field=field) from None
    return media
