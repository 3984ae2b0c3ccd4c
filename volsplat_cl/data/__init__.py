"""RealEstate10K-format data: chunk reader/writer, view sampling, datasets, synthetic scenes."""
import pathlib

from .dataset import DatasetConfig, Re10kDataset, Re10kEvalDataset, list_chunks
from .re10k import (ChunkError, Scene, cameras_to_pixel, decode_depth, decode_image, encode_depth,
                    encode_image, load_re10k_chunk, load_scene_frames, pixel_to_cameras, read_index,
                    read_raw_chunk, resize_and_crop, write_index, write_re10k_chunk)
from .sampling import (EvaluationEntry, NotEnoughFrames, ViewSampler, ViewSamplerConfig,
                       read_evaluation_index, write_evaluation_index)

__all__ = ["ChunkError", "DatasetConfig", "EvaluationEntry", "NotEnoughFrames", "Re10kDataset",
           "Re10kEvalDataset", "Scene", "ViewSampler", "ViewSamplerConfig", "cameras_to_pixel",
           "decode_depth", "decode_image", "encode_depth", "encode_image", "list_chunks",
           "load_re10k_chunk", "load_scene_frames", "pixel_to_cameras", "read_evaluation_index",
           "read_index", "read_raw_chunk", "resize_and_crop", "packaged_test_split", "write_evaluation_index",
           "write_index", "write_re10k_chunk", "make_data_main"]


def packaged_test_split() -> pathlib.Path:
    """The synthetic test split shipped inside the package (the embedded default dataset):
    chunks + index.json + evaluation_index_ctx2.json / evaluation_index_ctx6.json."""
    path = pathlib.Path(__file__).resolve().parent.parent / "assets" / "synthetic_test"
    if not (path / "index.json").exists():
        raise FileNotFoundError(f"the packaged test split is missing at {path}")
    return path


def make_data_main(argv=None) -> int:
    """``volsplat-cl make-data --scenes --frames --size --seed --out`` (imports the renderer lazily)."""
    from .synthetic import make_data_main as main
    return main(argv)
