"""Independent readers of the pretraining corpora the Rust tests write (tests/pretrain_corpora.rs).

  corpus_check.py read-tars OUT.json TAR...      webdataset samples via `tarfile`, grouped by key
  corpus_check.py read-parquet OUT.json FILE...  the `text` column via pyarrow (None for nulls)
  corpus_check.py write-parquet FILE             a FineWeb-like file written by pyarrow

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


def main():
    mode = sys.argv[1]
    if mode == "write-parquet":
        write_parquet(sys.argv[2])
        return
    out, paths = sys.argv[2], sys.argv[3:]
    result = read_tars(paths) if mode == "read-tars" else read_parquet(paths)
    with open(out, "w") as f:
        json.dump(result, f)


if __name__ == "__main__":
    main()
