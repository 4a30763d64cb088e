# A policy published by the learner, signed so that actors load only what the learner made.
# signature = HMAC-SHA256(key, canonical encoding of version, format, config and payload); see
# msgs_py/weights.py. Receivers never unpickle: the payload is safetensors, the config JSON.

std_msgs/Header header       # stamp: when the learner made it (not signed)
uint64 version               # increases with every publication; receivers reject versions not newer
string format                # payload format: "safetensors"
string config                # JSON: what the policy expects (obs kind, dims, ...), as the learner describes it
uint8[] payload              # the state dict as safetensors bytes
uint8[] signature            # 32 bytes
