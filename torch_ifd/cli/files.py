"""File planning of the ``torch-ifd`` commands: walk the input folders, pair every input with its
output, and check every output (never an input, never an existing file without ``--overwrite``,
its folder writable) before any image is processed.
"""
from __future__ import annotations

import errno
import os
import stat
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Set, Tuple

from .._formats import SUPPORTED_EXTENSIONS, is_image_path
from ._common import EXIT_FAILED, PROG, CLIError

__all__ = ["FolderScan", "collect_inputs", "plan_outputs", "prepare_folders", "header_cost", "skipped_line"]

@dataclass
class FolderScan:
    """What a walk of the input folders found besides images.

    ``skipped`` counts entries left out on purpose, by reason (one note); ``notes`` are one line
    each (link cycles, the output folder); ``problems`` name entries that should have been
    readable images or folders and are not (broken links, unreadable folders, devices): they are
    printed as errors and make the exit status 1, like an image that fails.
    """

    skipped: Dict[str, int] = field(default_factory=dict)
    notes: List[str] = field(default_factory=list)
    problems: List[str] = field(default_factory=list)
    visited: Set[Tuple[int, int]] = field(default_factory=set)  # (st_dev, st_ino) of every folder walked
    exclude: Optional[Tuple[int, int]] = None  # the output folder, when it already exists

    def skip(self, why: str) -> None:
        self.skipped[why] = self.skipped.get(why, 0) + 1


def _folder_key(st: os.stat_result) -> Tuple[int, int]:
    return st.st_dev, st.st_ino


def _link_problem(q: Path) -> Optional[str]:
    """Why the symbolic link ``q`` leads nowhere (dangling, a loop of links), or None."""
    try:
        q.stat()
    except OSError as e:
        target = os.readlink(q) if q.is_symlink() else "?"
        what = "a loop of links" if e.errno == errno.ELOOP else (e.strerror or str(e))
        return f"broken symbolic link '{q}' -> '{target}' ({what}); skipped"
    return None


def _scan_folder(root: Path, recursive: bool, scan: FolderScan, ancestors: Tuple[Path, ...] = ()) -> List[Path]:
    """Images under ``root`` (sorted); what is not an image goes into ``scan``.

    Every folder is walked once, recognised by device and inode: a symbolic link back to a folder
    being walked (a cycle) or to one already walked is skipped with a note, so links cannot make
    the walk endless or exponential.
    """
    try:
        entries = sorted(root.iterdir())
    except OSError as e:
        scan.problems.append(f"cannot list folder '{root}': {e.strerror or e}; skipped")
        return []
    found: List[Path] = []
    for q in entries:
        if q.name.startswith("."):
            scan.skip("hidden")
            continue
        problem = _link_problem(q) if q.is_symlink() else None
        if problem is not None:
            scan.problems.append(problem)
            continue
        try:
            st = q.stat()
        except OSError as e:  # vanished, or unreadable metadata
            scan.problems.append(f"cannot read '{q}': {e.strerror or e}; skipped")
            continue
        if stat.S_ISDIR(st.st_mode):
            key = _folder_key(st)
            if key == scan.exclude:
                scan.notes.append(f"skipped '{q}': it is the output folder")
            elif not recursive:
                scan.skip("sub-folder (use --recursive)")
            elif key in scan.visited:
                cycle = next((a for a in ancestors + (root,) if _folder_key(a.stat()) == key), None)
                scan.notes.append(f"skipped '{q}': " + (f"a link back to '{cycle}' (a cycle)" if cycle is not None
                                                        else "a second path to a folder already walked"))
            else:
                scan.visited.add(key)
                found.extend(_scan_folder(q, recursive, scan, ancestors + (root,)))
        elif not is_image_path(q):
            scan.skip("not a PNG/JPEG/TIFF")
        elif not stat.S_ISREG(st.st_mode):
            scan.problems.append(f"'{q}' is not a regular file ({_file_kind(st.st_mode)}); skipped")
        else:
            found.append(q)
    return found


def _file_kind(mode: int) -> str:
    for test, kind in ((stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISFIFO, "a named pipe"), (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return kind
    return "not a regular file"


def collect_inputs(items: Sequence[str], recursive: bool, output: Optional[str] = None
                    ) -> Tuple[List[Tuple[Path, Path]], FolderScan]:
    """``(file, path relative to its output folder)`` for every input, and what the folder walk found.

    The output folder, when it exists inside an input folder, is left out of the walk.
    """
    files: List[Tuple[Path, Path]] = []
    scan = FolderScan()
    if output:
        try:
            st = os.stat(output)
            scan.exclude = _folder_key(st) if stat.S_ISDIR(st.st_mode) else None
        except OSError:
            pass
    for item in items:
        p = Path(item)
        problem = _link_problem(p) if p.is_symlink() else None
        if problem is not None:
            raise CLIError(problem.replace("; skipped", ""))
        if p.is_dir():
            scan.visited.add(_folder_key(p.stat()))
            found = _scan_folder(p, recursive, scan)
            if not found:
                if scan.problems:  # nothing readable: say why, as a failure (exit 1)
                    raise CLIError(f"folder '{p}' holds no readable images: {scan.problems[-1]}", code=EXIT_FAILED)
                raise CLIError(f"folder '{p}' holds no images ({', '.join(SUPPORTED_EXTENSIONS)})"
                               + ("" if recursive else "; use --recursive for sub-folders"))
            files.extend((f, f.relative_to(p)) for f in found)
        elif p.is_file():
            if not is_image_path(p):
                raise CLIError(f"'{p}' is not a supported image (expected {', '.join(SUPPORTED_EXTENSIONS)})")
            files.append((p, Path(p.name)))
        elif p.exists():
            raise CLIError(f"'{p}' is neither a file nor a folder")
        else:
            raise CLIError(f"no such file or folder: '{p}'")
    seen = set()
    unique = []
    for f, rel in files:
        key = f.resolve()
        if key not in seen:
            seen.add(key)
            unique.append((f, rel))
    return unique, scan


def plan_outputs(inputs: List[Tuple[Path, Path]], output: Optional[str], folder_mode: bool, overwrite: bool,
                  protected: Sequence[Path] = ()) -> List[Tuple[Path, Path]]:
    if output is None:
        raise CLIError("an output is required: -o OUT (a file for one input, a folder for several)")
    out = Path(output)
    if folder_mode or out.is_dir() or output.endswith(("/", os.sep)):
        if out.exists() and not out.is_dir():
            raise CLIError(f"-o '{out}' must be a folder when denoising several images or a folder")
        if not out.exists() and is_image_path(out) and not output.endswith(("/", os.sep)):
            raise CLIError(f"-o '{out}' looks like an image file, but several images need an output folder "
                           f"(a name without an image extension, or end it with '/')")
        pairs = [(src, out / rel) for src, rel in inputs]
    else:
        if not is_image_path(out):
            raise CLIError(f"-o '{out}' must end in .png, .jpg, .jpeg, .tif or .tiff (or in '/' to write into a folder)")
        pairs = [(inputs[0][0], out)]
    input_keys = {i.resolve(): i for i, _ in inputs}
    input_keys.update({Path(p).resolve(): Path(p) for p in protected})
    targets = set()
    for src, dst in pairs:
        key = dst.resolve()
        if key in input_keys:
            raise CLIError(f"output '{dst}' would overwrite the input '{input_keys[key]}'; choose another output")
        if key in targets:
            raise CLIError(f"two inputs named '{src.name}' would both be written to '{dst}'")
        targets.add(key)
        if dst.exists() and dst.is_dir():
            raise CLIError(f"output '{dst}' is a folder")
        if os.path.lexists(dst) and not overwrite:  # a symbolic link, even a dangling one, exists
            raise CLIError(f"output '{dst}' exists{' (a symbolic link)' if dst.is_symlink() else ''}; "
                           f"pass --overwrite to replace it")
    return pairs


def prepare_folders(pairs: List[Tuple[Path, Path]], create: bool) -> None:
    """Create the output folders (folder mode) and prove each is writable, before any work.

    A probe file is created and removed in each folder: permission bits alone do not tell (root,
    read-only mounts, /proc). Folders created here are removed again when a check fails.
    """
    import tempfile

    from ..io import signals_held

    created: List[Path] = []
    try:
        for folder in sorted({dst.parent for _, dst in pairs}):
            if not folder.is_dir():
                if not create:
                    raise CLIError(f"output folder does not exist: '{folder}' (for '{pairs[0][1]}')")
                missing = [p for p in [folder, *folder.parents] if not p.exists()]
                try:  # another run may create the same folders meanwhile: that is no error
                    folder.mkdir(parents=True, exist_ok=True)
                except OSError as e:
                    raise CLIError(f"cannot create output folder '{folder}': {e.strerror or e}") from None
                created.extend(reversed(missing))
            try:
                with signals_held():  # no signal between creating the probe and removing it
                    fd, probe = tempfile.mkstemp(prefix=".torch-ifd-probe.", dir=folder)
                    os.close(fd)
                    os.unlink(probe)
            except OSError as e:
                target = next(dst for _, dst in pairs if dst.parent == folder)
                raise CLIError(f"cannot write '{target}': output folder '{folder}' is not writable ({e.strerror or e})") from None
    except CLIError:
        for p in reversed(created):
            try:
                p.rmdir()
            except OSError:
                pass
        raise


def header_cost(path: Path) -> int:
    """The work of denoising an image, from its header (no decoding): pixels x colour planes; 1 if unreadable.

    Colour images are denoised on 3 planes, gray on 1; alpha is copied, not denoised.
    """
    from ..io import logged_by

    try:
        with warnings.catch_warnings(), logged_by("tifffile"):  # the read says it, once, naming the file
            warnings.simplefilter("ignore")  # e.g. Pillow's DecompressionBombWarning: read_image decides
            if path.suffix.lower() in (".tif", ".tiff"):
                import tifffile

                with tifffile.TiffFile(path) as tif:
                    page = tif.pages[0]
                    pixels, samples = int(page.imagewidth) * int(page.imagelength), int(page.samplesperpixel)
            else:
                from PIL import Image

                with Image.open(path) as im:
                    pixels, samples = im.width * im.height, len(im.getbands())
        return max(1, pixels * (3 if samples >= 3 else 1))
    except Exception:  # a file that cannot even be parsed fails fast on whichever rank reads it
        return 1


def skipped_line(skipped: Dict[str, int]) -> str:
    total = sum(skipped.values())
    reasons = ", ".join(f"{n} {why}" for why, n in sorted(skipped.items()))
    return f"{PROG}: note: skipped {total} entr{'y' if total == 1 else 'ies'} in input folders: {reasons}"
