"""Independent readers of the pretraining corpora the Rust tests write (tests/pretrain_corpora.rs).

  corpus_check.py read-tars OUT.json TAR...      webdataset samples via `tarfile`, grouped by key
  corpus_check.py read-parquet OUT.json FILE...  the `text` column via pyarrow (None for nulls)
  corpus_check.py write-parquet FILE             a FineWeb-like file written by pyarrow
  corpus_check.py write-hf-saved DIR SPEC.json   a Hugging Face `save_to_disk` folder (see
                                                 write_hf_saved) written with pyarrow

Everything read is written as JSON, for the test to compare with what pwm's readers found.
"""
import json
import sys
import tarfile


def read_tars(paths):
    samples = []
    for path in paths:
        with tarfile.open(path, "r:") as tar:
            current, members = None, {}
            for m in tar.getmembers():
                if not m.isfile():
                    continue
                directory, _, name = m.name.rpartition("/")
                stem, _, ext = name.partition(".")
                key = f"{directory}/{stem}" if directory else stem
                if key != current and members:
                    samples.append(members)
                    members = {}
                current = key
                members["key"] = key
                data = tar.extractfile(m).read()
                if ext == "txt":
                    members["caption"] = data.decode("utf-8")
                elif ext == "json":
                    members["json"] = json.loads(data)
                else:
                    members["image_bytes"] = len(data)
            if members:
                samples.append(members)
    return samples


def read_parquet(paths):
    import pyarrow.parquet as pq

    docs = []
    for path in paths:
        docs.extend(pq.read_table(path, columns=["text"]).column("text").to_pylist())
    return docs


def write_parquet(path):
    import pyarrow as pa
    import pyarrow.parquet as pq

    table = pa.table({
        "text": ["FineWeb document one.", None, "Document two, ünïcode.", "", "Third."],
        "id": ["<urn:1>", "<urn:2>", "<urn:3>", "<urn:4>", "<urn:5>"],
        "token_count": [4, 0, 5, 0, 2],
    })
    # datatrove's writer default (snappy), in row groups of two rows.
    pq.write_table(table, path, compression="snappy", row_group_size=2)


def write_hf_split(folder, rows, shards, split, image_type):
    """One `Dataset.save_to_disk` folder as `datasets` writes it: Arrow IPC *stream* files
    `data-0000i-of-0000n.arrow` (the schema carrying the features under the `huggingface`
    metadata key), `state.json` listing them and `dataset_info.json` with the features."""
    import os
    import pyarrow as pa

    os.makedirs(folder, exist_ok=True)
    turn = pa.struct([("from", pa.string()), ("value", pa.string())])
    image = pa.struct([("bytes", pa.binary()), ("path", pa.string())]) if image_type == "image" else pa.string()
    schema = pa.schema([("id", pa.string()), ("image", image), ("conversations", pa.list_(turn))])
    string = {"dtype": "string", "_type": "Value"}
    features = {"id": string, "image": {"_type": "Image"} if image_type == "image" else string,
                "conversations": [{"from": string, "value": string}]}
    schema = schema.with_metadata({"huggingface": json.dumps({"info": {"features": features}})})

    def image_cell(r):
        if image_type != "image":
            return r.get("image_file") or ""
        if r.get("image_path_only"):
            return {"bytes": None, "path": r["image_file"]}
        if r.get("image_file") is None:
            return None
        with open(r["image_file"], "rb") as f:
            return {"bytes": f.read(), "path": None}

    names = [f"data-{i:05d}-of-{shards:05d}.arrow" for i in range(shards)]
    per = -(-len(rows) // shards)
    for i, name in enumerate(names):
        part = rows[i * per:(i + 1) * per]
        cols = {
            "id": [r["id"] for r in part],
            "image": [image_cell(r) for r in part],
            "conversations": [[{"from": f, "value": v} for f, v in r["conversations"]] for r in part],
        }
        table = pa.Table.from_pydict(cols, schema=schema)
        with pa.OSFile(os.path.join(folder, name), "wb") as sink, pa.ipc.new_stream(sink, schema) as w:
            # Record batches of 2 rows, so that a shard holds several.
            for batch in table.to_batches(max_chunksize=2):
                w.write_batch(batch)
    state = {"_data_files": [{"filename": n} for n in names], "_fingerprint": "0123456789abcdef",
             "_format_columns": None, "_format_kwargs": {}, "_format_type": None,
             "_output_all_columns": False, "_split": split}
    info = {"builder_name": None, "citation": "", "config_name": None, "dataset_name": None,
            "dataset_size": None, "description": "", "download_checksums": None, "download_size": None,
            "features": features, "homepage": "", "license": "", "post_processed": None,
            "post_processing_size": None, "size_in_bytes": None, "splits": None, "supervised_keys": None,
            "version": None}
    with open(os.path.join(folder, "state.json"), "w") as f:
        json.dump(state, f, indent=2, sort_keys=True)
    with open(os.path.join(folder, "dataset_info.json"), "w") as f:
        json.dump(info, f, indent=2, sort_keys=True)


def write_hf_saved(folder, spec_path):
    """SPEC: {"rows": [{"id", "image_file" (path or null), "image_path_only" (bool: store only
    the path, as `datasets` does for an image it did not embed), "conversations": [[from,
    value], ...]}], "shards": n, "image_type": "image" | "string"} for a `Dataset`, or with
    "splits": {split: rows} instead of "rows" for a `DatasetDict`."""
    import os

    with open(spec_path) as f:
        spec = json.load(f)
    image_type = spec.get("image_type", "image")
    if "splits" not in spec:
        write_hf_split(folder, spec["rows"], spec["shards"], None, image_type)
        return
    for split, rows in spec["splits"].items():
        write_hf_split(os.path.join(folder, split), rows, spec["shards"], split, image_type)
    with open(os.path.join(folder, "dataset_dict.json"), "w") as f:
        json.dump({"splits": list(spec["splits"])}, f)


def main():
    mode = sys.argv[1]
    if mode == "write-parquet":
        write_parquet(sys.argv[2])
        return
    if mode == "write-hf-saved":
        write_hf_saved(sys.argv[2], sys.argv[3])
        return
    out, paths = sys.argv[2], sys.argv[3:]
    result = read_tars(paths) if mode == "read-tars" else read_parquet(paths)
    with open(out, "w") as f:
        json.dump(result, f)


if __name__ == "__main__":
    main()
