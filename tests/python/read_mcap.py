"""Independent reader for the logger tests: the `mcap` package reads a recording and
prints, as one JSON object, the message count per topic, the message encodings, the
schema names, the metadata names, and whether every message of a JSON export validates
against its channel's JSON Schema (with the `jsonschema` package)."""
import json
import sys
from collections import Counter

import jsonschema
from mcap.reader import make_reader


def main(path, validate):
    counts, encodings, schemas = Counter(), set(), set()
    invalid, checked = 0, 0
    validators = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        metadata = [m.name for m in reader.iter_metadata()]
        for schema, channel, message in reader.iter_messages():
            counts[channel.topic] += 1
            encodings.add(channel.message_encoding)
            if schema is not None:
                schemas.add(schema.name)
            if validate and schema is not None:
                v = validators.get(schema.id)
                if v is None:
                    v = jsonschema.Draft202012Validator(json.loads(schema.data))
                    validators[schema.id] = v
                errors = list(v.iter_errors(json.loads(message.data)))
                invalid += bool(errors)
                checked += 1
    print(json.dumps({"counts": counts, "encodings": sorted(encodings), "schemas": sorted(schemas),
                      "metadata": metadata, "checked": checked, "invalid": invalid}))


if __name__ == "__main__":
    main(sys.argv[1], len(sys.argv) > 2 and sys.argv[2] == "--validate")
