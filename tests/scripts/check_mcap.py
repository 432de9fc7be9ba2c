"""An independent check of a trackbus recording: reads it with the Python
`mcap` package (not the Rust code that wrote it), validates every message
against its channel's JSON Schema with `jsonschema`, and prints what it
found as JSON on stdout:

    {"complete": bool,            # summary section and footer present
     "channels": {topic: {"schema": name, "schema_encoding": ..,
                          "message_encoding": .., "messages": n,
                          "invalid": n, "first_error": str|null}},
     "statistics_counts": {topic: n} | null,   # the summary's counts
     "attachments": {name: text}, "metadata": {name: {k: v}},
     "error": str|null}           # what stopped a damaged file

Usage: python check_mcap.py FILE.mcap
"""

import json
import sys

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader
from mcap.records import Attachment, Channel, DataEnd, Message, Metadata, Schema

try:
    import jsonschema
except ImportError:  # validation is skipped, and says so
    jsonschema = None


def main(path):
    out = {
        "complete": False,
        "channels": {},
        "statistics_counts": None,
        "attachments": {},
        "metadata": {},
        "error": None,
        "validated": jsonschema is not None,
    }
    # A complete file: its summary (channels, schemas, statistics).
    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        if summary is not None and summary.statistics is not None:
            out["complete"] = True
            out["statistics_counts"] = {
                summary.channels[cid].topic: n
                for cid, n in summary.statistics.channel_message_counts.items()
            }
    except Exception as e:  # no footer: a crashed recorder's file
        out["summary_error"] = str(e)

    # Every record in order, as a streaming reader sees it: works on a
    # file without summary or footer, up to where it is cut.
    schemas, channels, validators = {}, {}, {}
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, skip_magic=False).records:
                if isinstance(record, DataEnd):
                    break  # the summary section repeats schemas and channels
                if isinstance(record, Schema):
                    schemas[record.id] = record
                elif isinstance(record, Channel):
                    schema = schemas.get(record.schema_id)
                    channels[record.id] = record
                    out["channels"][record.topic] = {
                        "schema": schema.name if schema else None,
                        "schema_encoding": schema.encoding if schema else None,
                        "message_encoding": record.message_encoding,
                        "metadata": dict(record.metadata),
                        "messages": 0,
                        "invalid": 0,
                        "first_error": None,
                    }
                    if schema and schema.encoding == "jsonschema" and jsonschema:
                        validators[record.id] = jsonschema.Draft202012Validator(
                            json.loads(schema.data)
                        )
                elif isinstance(record, Message):
                    ch = channels[record.channel_id]
                    entry = out["channels"][ch.topic]
                    entry["messages"] += 1
                    try:
                        msg = json.loads(record.data)
                        v = validators.get(record.channel_id)
                        if v is not None:
                            v.validate(msg)
                    except Exception as e:
                        entry["invalid"] += 1
                        if entry["first_error"] is None:
                            entry["first_error"] = str(e)[:300]
                elif isinstance(record, Attachment):
                    out["attachments"].setdefault(
                        record.name, record.data.decode("utf-8", "replace")
                    )
                elif isinstance(record, Metadata):
                    out["metadata"][record.name] = dict(record.metadata)
        except (McapError, EOFError, ValueError, OSError) as e:
            out["error"] = f"{type(e).__name__}: {e}"
    json.dump(out, sys.stdout)


if __name__ == "__main__":
    main(sys.argv[1])
