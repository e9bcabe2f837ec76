extends Reference
# JSON for the pose service, keeping every digit of a number.
#
# Godot 3's JSON.print writes floats with 6 decimals, which would move a target by up to
# 5e-7 units and round every answer read back; this writer keeps 17 significant digits.
# Reading uses the engine's parser (JSON.parse keeps doubles; every number comes back a float).
# Godot 4: JSON.parse_string(text) instead of JSON.parse(text).result.


static func write(value) -> String:
	match typeof(value):
		TYPE_NIL:
			return "null"
		TYPE_BOOL:
			return "true" if value else "false"
		TYPE_INT:
			return str(value)
		TYPE_REAL:
			return number(value)
		TYPE_STRING:
			return quote(value)
		TYPE_VECTOR3:
			return "[%s,%s,%s]" % [number(value.x), number(value.y), number(value.z)]
		TYPE_QUAT:
			# The API's order: w, x, y, z.
			return "[%s,%s,%s,%s]" % [number(value.w), number(value.x), number(value.y), number(value.z)]
		TYPE_DICTIONARY:
			var parts = []
			for key in value:
				parts.append(quote(str(key)) + ":" + write(value[key]))
			return "{" + PoolStringArray(parts).join(",") + "}"
		TYPE_ARRAY, TYPE_REAL_ARRAY, TYPE_INT_ARRAY, TYPE_VECTOR3_ARRAY, TYPE_STRING_ARRAY:
			var parts = []
			for item in value:
				parts.append(write(item))
			return "[" + PoolStringArray(parts).join(",") + "]"
	push_error("iik_json: cannot write a value of type %d" % typeof(value))
	return "null"


static func number(x: float) -> String:
	if is_nan(x) or is_inf(x):
		push_error("iik_json: JSON has no NaN or infinity")
		return "null"
	if x == floor(x) and abs(x) < 9007199254740992.0:
		# Integral: written as an integer, as the server writes counts and ids (JSON.parse
		# reads every number as a float).
		return "%d" % int(x)
	var magnitude = abs(x)
	if magnitude >= 1e-4 and magnitude < 1e15:
		# Fixed point with enough decimals for 17 significant digits.
		var places = int(clamp(16 - floor(log(magnitude) / log(10.0)), 1, 20))
		return ("%." + str(places) + "f") % x
	var exponent = int(floor(log(magnitude) / log(10.0)))
	return ("%.16f" % (x / pow(10.0, exponent))) + "e" + str(exponent)


static func quote(s: String) -> String:
	var out = "\""
	for i in range(s.length()):
		var c = s[i]
		var code = s.ord_at(i)
		if c == "\"":
			out += "\\\""
		elif c == "\\":
			out += "\\\\"
		elif c == "\n":
			out += "\\n"
		elif c == "\r":
			out += "\\r"
		elif c == "\t":
			out += "\\t"
		elif code < 0x20:
			out += "\\u%04x" % code
		else:
			out += c
	return out + "\""


# {"ok": true, "value": ...} or {"ok": false, "message": "..."}.
static func parse(text: String) -> Dictionary:
	var parsed = JSON.parse(text)
	if parsed.error != OK:
		return {"ok": false, "message": "invalid JSON at line %d: %s" % [parsed.error_line, parsed.error_string]}
	return {"ok": true, "value": parsed.result}
