-- Wireshark dissector for npcs's plant and controller datagrams (docs/protocol.md).
--
-- Load it with `tshark -X lua_script:$(npcs wireshark --path) ...`, or copy it into a Lua
-- plugins folder (`npcs wireshark --install`). It finds npcs datagrams on any UDP port by their
-- magic "NP" (heuristic), or on a port chosen with Decode As.
--
-- Protocol versions 2 and 3: a 32-byte header (magic, version, type, flags, payload length,
-- session, epoch, sequence number), a state, control or hello payload, and a tag.
--   version 2: payload in clear, a 32-byte HMAC-SHA256 tag over header and payload (none on an
--              --insecure link): every field is decoded; the tag is shown, not verified.
--   version 3: ChaCha20-Poly1305: the header in clear (the associated data), the payload
--              encrypted, a 16-byte Poly1305 tag; the nonce (4 zero bytes, the sequence number)
--              and which derived key seals it are shown; the payload is not decoded (that needs
--              the key).
-- Version 1 (a 24-byte header) is retired: its datagrams are flagged as `version`, as the
-- nodes refuse them.
--
-- A datagram that an npcs receiver refuses for its form is flagged as malformed, with the
-- codec's reason (npcs.malformed.reason), in the codec's order (npcs.network.wire): first the
-- checks before the tag (scan: short, magic, version, length, type), then the payload's
-- (decode: length, reserved, shape, length, range of the ticks, nonfinite, range of the
-- values), which a receiver makes only once the tag verified (this dissector assumes it does;
-- in version 3 it checks only what the clear header decides). The receiver it is judged as is
-- the one of the datagram's own link: version 3 for a version-3 datagram; version 2 without a
-- tag when the datagram is exactly header and payload long (an --insecure link); else version 2
-- with its tag (the default link).

local npcs = Proto("npcs", "npcs networked predictive control")

local HEADER = 32
local HMAC_TAG, AEAD_TAG = 32, 16
local V_HMAC, V_AEAD = 2, 3
local STATE, CONTROL, HELLO = 1, 2, 3
local TYPES = { [STATE] = "state", [CONTROL] = "control", [HELLO] = "hello" }
local VERSIONS = { [1] = "retired", [V_HMAC] = "HMAC-SHA256", [V_AEAD] = "ChaCha20-Poly1305" }
local STATE_HEAD, CONTROL_HEAD, HELLO_SIZE = 28, 20, 8
local MAX_AXES, MAX_COUNT = 6, 4096
local MAX_VALUE = 1e12
local MAX_TICK = UInt64(0, 0x40000000) -- 2^62
local MAX_TICK_SIGNED = Int64(0, 0x40000000)
local MINUS_ONE = Int64(-1)

local f = npcs.fields
f.magic = ProtoField.string("npcs.magic", "Magic")
f.version = ProtoField.uint8("npcs.version", "Version", base.DEC, VERSIONS)
f.type = ProtoField.uint8("npcs.type", "Type", base.DEC, TYPES)
f.flags = ProtoField.uint16("npcs.flags", "Flags", base.HEX)
f.braking = ProtoField.bool("npcs.flags.braking", "Plant braking", 16, nil, 0x0001)
f.clamped = ProtoField.bool("npcs.flags.clamped", "Last input clamped", 16, nil, 0x0002)
f.length = ProtoField.uint16("npcs.length", "Payload length")
f.session = ProtoField.uint64("npcs.session", "Session", base.HEX)
f.epoch = ProtoField.uint64("npcs.epoch", "Epoch", base.HEX)
f.seq = ProtoField.uint64("npcs.seq", "Sequence number")
f.tick = ProtoField.uint64("npcs.state.tick", "Tick")
f.in_use_answer = ProtoField.int64("npcs.state.in_use_answer", "Packet in use answers tick")
f.in_use_arrival = ProtoField.int64("npcs.state.in_use_arrival", "Packet in use arrived at tick")
f.axes = ProtoField.uint8("npcs.axes", "Axes")
f.padding = ProtoField.bytes("npcs.padding", "Padding")
f.axis = ProtoField.uint8("npcs.axis", "Axis")
f.y1 = ProtoField.double("npcs.state.y1", "Position [m]")
f.y2 = ProtoField.double("npcs.state.y2", "Velocity [m/s]")
f.y2_prev = ProtoField.double("npcs.state.y2_prev", "Velocity at the previous tick [m/s]")
f.u_prev = ProtoField.double("npcs.state.u_prev", "Input applied over the previous tick [m/s^2]")
f.answer_tick = ProtoField.uint64("npcs.control.answer_tick", "Answers state tick")
f.start_tick = ProtoField.uint64("npcs.control.start_tick", "First value for tick")
f.count = ProtoField.uint16("npcs.control.count", "Values per axis")
f.value = ProtoField.double("npcs.control.value", "Input [m/s^2]")
f.hello_answer = ProtoField.uint64("npcs.hello.answer_tick", "Answers state tick")
f.ciphertext = ProtoField.bytes("npcs.aead.ciphertext", "Encrypted payload")
f.aead_tag = ProtoField.bytes("npcs.aead.tag", "Poly1305 tag")
f.nonce = ProtoField.bytes("npcs.aead.nonce", "Nonce")
f.aead_key = ProtoField.string("npcs.aead.key", "Key")
f.mac = ProtoField.bytes("npcs.mac", "HMAC-SHA256 tag")
f.tag_status = ProtoField.string("npcs.tag.status", "Tag status")
f.data = ProtoField.bytes("npcs.data", "Undecoded bytes")
f.reason = ProtoField.string("npcs.malformed.reason", "Refused by the receiver as")

local e_malformed = ProtoExpert.new("npcs.malformed", "Malformed npcs datagram", expert.group.MALFORMED, expert.severity.ERROR)
local e_tag = ProtoExpert.new("npcs.tag.unverified", "Tag not verified (needs the key)", expert.group.SECURITY, expert.severity.NOTE)
local e_insecure = ProtoExpert.new("npcs.tag.absent", "No tag: an --insecure link", expert.group.SECURITY, expert.severity.WARN)
local e_encrypted = ProtoExpert.new("npcs.aead.encrypted", "Payload encrypted (ChaCha20-Poly1305): decoding it needs the key", expert.group.SECURITY, expert.severity.NOTE)
npcs.experts = { e_malformed, e_tag, e_insecure, e_encrypted }

-- flag the datagram; `reasons` is one codec reason, or several when which one the receiver
-- finds depends on encrypted bytes
local function malformed(tree, reasons, text)
    if type(reasons) == "string" then reasons = { reasons } end
    for _, r in ipairs(reasons) do tree:add(f.reason, r):set_generated() end
    tree:add_proto_expert_info(e_malformed, table.concat(reasons, " or ") .. ": " .. text)
    return table.concat(reasons, "/")
end

local function finite(x)
    return x == x and x ~= math.huge and x ~= -math.huge
end

-- `n` doubles from offset `off` into `tree` (the i-th labelled with tick `first + i` if given),
-- noting in `bad` what the codec's value checks find (wire._floats: a non-finite value is
-- refused before one beyond MAX_VALUE)
local function values(tvb, tree, field, off, n, bad, first)
    for i = 0, n - 1 do
        local v = tvb(off + 8 * i, 8):float()
        local item = tree:add(field, tvb(off + 8 * i, 8))
        if first then item:append_text(" (tick " .. tostring(first + i) .. ")") end
        if not finite(v) then bad.nonfinite = true elseif math.abs(v) > MAX_VALUE then bad.range = true end
    end
end

local function value_reason(tree, bad)
    if bad.nonfinite then return malformed(tree, "nonfinite", "a value is NaN or infinite") end
    if bad.range then return malformed(tree, "range", "a value beyond 1e12") end
    return nil
end

local function dissect_state(tvb, tree, off, plen, flags)
    if plen < STATE_HEAD then return malformed(tree, "length", "state payload shorter than 28 bytes") end
    local tick = tvb(off, 8):uint64()
    local ans = tvb(off + 8, 8):int64()
    local arr = tvb(off + 16, 8):int64()
    local n = tvb(off + 24, 1):uint()
    tree:add(f.tick, tvb(off, 8))
    tree:add(f.in_use_answer, tvb(off + 8, 8))
    tree:add(f.in_use_arrival, tvb(off + 16, 8))
    tree:add(f.axes, tvb(off + 24, 1))
    tree:add(f.padding, tvb(off + 25, 3))
    if tvb(off + 25, 3):uint() ~= 0 then return malformed(tree, "reserved", "padding must be zero") end
    if bit.band(flags, 0xfffc) ~= 0 then return malformed(tree, "reserved", "state flags beyond bits 0 and 1") end
    if n < 1 or n > MAX_AXES then return malformed(tree, "shape", "axes " .. n .. " (1.." .. MAX_AXES .. ")") end
    if plen ~= STATE_HEAD + 32 * n then
        return malformed(tree, "length", "state payload of " .. plen .. " bytes for " .. n .. " axes")
    end
    if tick >= MAX_TICK or ans < MINUS_ONE or ans >= MAX_TICK_SIGNED or arr < MINUS_ONE or arr >= MAX_TICK_SIGNED then
        return malformed(tree, "range", "tick out of range")
    end
    local bad = {}
    for a = 0, n - 1 do
        local base = off + STATE_HEAD + 32 * a
        local at = tree:add(f.axis, tvb(base, 32), a)
        at:set_text("Axis " .. a)
        values(tvb, at, f.y1, base, 1, bad)
        values(tvb, at, f.y2, base + 8, 1, bad)
        values(tvb, at, f.y2_prev, base + 16, 1, bad)
        values(tvb, at, f.u_prev, base + 24, 1, bad)
    end
    return value_reason(tree, bad), "state tick=" .. tostring(tick) .. " axes=" .. n
end

local function dissect_control(tvb, tree, off, plen, flags)
    if plen < CONTROL_HEAD then return malformed(tree, "length", "control payload shorter than 20 bytes") end
    local answer = tvb(off, 8):uint64()
    local start = tvb(off + 8, 8):uint64()
    local n = tvb(off + 16, 1):uint()
    local c = tvb(off + 18, 2):uint()
    tree:add(f.answer_tick, tvb(off, 8))
    tree:add(f.start_tick, tvb(off + 8, 8))
    tree:add(f.axes, tvb(off + 16, 1))
    tree:add(f.padding, tvb(off + 17, 1))
    tree:add(f.count, tvb(off + 18, 2))
    if tvb(off + 17, 1):uint() ~= 0 then return malformed(tree, "reserved", "padding must be zero") end
    if flags ~= 0 then return malformed(tree, "reserved", "control flags must be zero") end
    if n < 1 or n > MAX_AXES or c < 1 or c > MAX_COUNT then
        return malformed(tree, "shape", "axes " .. n .. ", values " .. c)
    end
    if plen ~= CONTROL_HEAD + 8 * n * c then
        return malformed(tree, "length", "control payload of " .. plen .. " bytes for " .. n .. " x " .. c .. " values")
    end
    if answer >= MAX_TICK or start >= MAX_TICK then return malformed(tree, "range", "tick out of range") end
    local bad = {}
    for a = 0, n - 1 do
        local base = off + CONTROL_HEAD + 8 * c * a
        local at = tree:add(f.axis, tvb(base, 8 * c), a)
        at:set_text("Axis " .. a .. ": " .. c .. " values")
        values(tvb, at, f.value, base, c, bad, start)
    end
    return value_reason(tree, bad),
        "control answers=" .. tostring(answer) .. " start=" .. tostring(start) .. " values=" .. n .. "x" .. c
end

local function dissect_hello(tvb, tree, off, plen, flags)
    if plen ~= HELLO_SIZE then return malformed(tree, "length", "hello payload of " .. plen .. " bytes, not 8") end
    local answer = tvb(off, 8):uint64()
    tree:add(f.hello_answer, tvb(off, 8))
    if flags ~= 0 then return malformed(tree, "reserved", "hello flags must be zero") end
    if answer >= MAX_TICK then return malformed(tree, "range", "tick out of range") end
    return nil, "hello answers=" .. tostring(answer)
end

-- whether some control shape (n axes, c values) fills `k` values
local function control_fits(k)
    for n = 1, MAX_AXES do
        if k % n == 0 and k / n >= 1 and k / n <= MAX_COUNT then return true end
    end
    return false
end

-- version 3: the payload is ciphertext; of the codec's payload checks only those that the
-- clear header decides are made (the payload length; the flags)
local function dissect_encrypted(tvb, tree, kind, plen, flags)
    local session, epoch = tvb(8, 8):uint64(), tvb(16, 8):uint64()
    local ct = tree:add(f.ciphertext, tvb(HEADER, plen))
    ct:append_text(" (" .. plen .. " bytes)")
    tree:add_proto_expert_info(e_encrypted)
    local nonce = ByteArray.new("00000000") .. tvb(24, 8):bytes()
    tree:add(f.nonce, nonce:tvb("npcs nonce")()):set_generated()
    local label
    if kind == STATE then
        label = 'HMAC-SHA256(K, "npcs-v3 state" | session ' .. session:tohex() .. ")"
    else
        label = 'HMAC-SHA256(K, "npcs-v3 control" | session ' .. session:tohex() .. " | epoch " .. epoch:tohex() .. ")"
    end
    tree:add(f.aead_key, label):set_generated()
    local undecided = { "reserved", "shape", "length" } -- decode's order; which one needs the plaintext
    local what = TYPES[kind] .. " (encrypted, " .. plen .. " bytes)"
    if kind == STATE then
        if plen < STATE_HEAD then return malformed(tree, "length", "state payload shorter than 28 bytes") end
        if bit.band(flags, 0xfffc) ~= 0 then return malformed(tree, "reserved", "state flags beyond bits 0 and 1") end
        local rest = plen - STATE_HEAD
        if rest % 32 ~= 0 or rest / 32 < 1 or rest / 32 > MAX_AXES then
            return malformed(tree, undecided, "no state packet has a payload of " .. plen .. " bytes (the receiver's reason depends on the encrypted bytes)")
        end
        return nil, what
    elseif kind == CONTROL then
        if plen < CONTROL_HEAD then return malformed(tree, "length", "control payload shorter than 20 bytes") end
        if flags ~= 0 then return malformed(tree, "reserved", "control flags must be zero") end
        local rest = plen - CONTROL_HEAD
        if rest % 8 ~= 0 or not control_fits(rest / 8) then
            return malformed(tree, undecided, "no control packet has a payload of " .. plen .. " bytes (the receiver's reason depends on the encrypted bytes)")
        end
        return nil, what
    end
    if plen ~= HELLO_SIZE then return malformed(tree, "length", "hello payload of " .. plen .. " bytes, not 8") end
    if flags ~= 0 then return malformed(tree, "reserved", "hello flags must be zero") end
    return nil, what
end

-- a 64-bit number in hex without leading zeros (the Info column)
local function short_hex(u)
    local s = u:tohex():gsub("^0+", "")
    return s == "" and "0" or s
end

local function header_fields(tvb, tree, kind)
    local ft = tree:add(f.flags, tvb(4, 2))
    if kind == STATE then
        ft:add(f.braking, tvb(4, 2))
        ft:add(f.clamped, tvb(4, 2))
    end
    tree:add(f.length, tvb(6, 2))
    tree:add(f.session, tvb(8, 8))
    local et = tree:add(f.epoch, tvb(16, 8))
    if kind == STATE then
        et:append_text(" (the controller's, echoed by the plant; 0: none yet)")
    elseif TYPES[kind] then
        et:append_text(" (the controller's)")
    end
    tree:add(f.seq, tvb(24, 8))
end

function npcs.dissector(tvb, pinfo, root)
    local len = tvb:len()
    pinfo.cols.protocol = "NPCS"
    local tree = root:add(npcs, tvb())
    if len < HEADER then
        if len >= 2 then tree:add(f.magic, tvb(0, 2)) end
        if len >= 3 then tree:add(f.version, tvb(2, 1)) end
        malformed(tree, "short", len .. " bytes, the header alone is 32")
        pinfo.cols.info:set("malformed (short)")
        return len
    end
    local magic_ok = tvb(0, 2):bytes():tohex() == "4E50" -- "NP"
    local version = tvb(2, 1):uint()
    local kind = tvb(3, 1):uint()
    local flags = tvb(4, 2):uint()
    local plen = tvb(6, 2):uint()
    local known = magic_ok and (version == V_HMAC or version == V_AEAD)
    -- the receiver this datagram is judged as, and the tag that receiver expects
    local tag = HMAC_TAG
    if known and version == V_AEAD then
        tag = AEAD_TAG
    elseif known and len == HEADER + plen then
        tag = 0
    end
    tree:add(f.magic, tvb(0, 2))
    tree:add(f.version, tvb(2, 1))
    if known then
        tree:add(f.type, tvb(3, 1))
        header_fields(tvb, tree, kind)
    end
    local reason, info
    if len < HEADER + tag then
        reason = malformed(tree, "short", len .. " bytes, header and tag are " .. (HEADER + tag))
    elseif not magic_ok then
        reason = malformed(tree, "magic", "not 'NP'")
    elseif not known then
        local why = version == 1 and "version 1 is retired" or "version " .. version .. " is not 2 or 3"
        reason = malformed(tree, "version", why)
    elseif plen ~= len - HEADER - tag then
        local holds = (len - HEADER - tag) .. " after the header and the " .. tag .. "-byte tag"
        if version == V_HMAC then holds = holds .. " (" .. (len - HEADER) .. " without a tag)" end
        reason = malformed(tree, "length", "header says " .. plen .. " payload bytes, the datagram holds " .. holds)
    elseif not TYPES[kind] then
        reason = malformed(tree, "type", "unknown type " .. kind)
    elseif version == V_AEAD then
        reason, info = dissect_encrypted(tvb, tree, kind, plen, flags)
    elseif kind == STATE then
        reason, info = dissect_state(tvb, tree, HEADER, plen, flags)
    elseif kind == CONTROL then
        reason, info = dissect_control(tvb, tree, HEADER, plen, flags)
    else
        reason, info = dissect_hello(tvb, tree, HEADER, plen, flags)
    end
    local framed = known and plen == len - HEADER - tag and len >= HEADER + tag
    if framed and tag == HMAC_TAG then
        tree:add(f.mac, tvb(len - tag, tag))
        tree:add(f.tag_status, "present, not verified (needs the key)"):set_generated()
        tree:add_proto_expert_info(e_tag)
    elseif framed and tag == AEAD_TAG then
        tree:add(f.aead_tag, tvb(len - tag, tag))
        tree:add(f.tag_status, "present, not verified (needs the key)"):set_generated()
        tree:add_proto_expert_info(e_tag)
    elseif framed then
        tree:add(f.tag_status, "absent (an --insecure link)"):set_generated()
        tree:add_proto_expert_info(e_insecure)
    elseif known and len > HEADER then
        tree:add(f.data, tvb(HEADER, len - HEADER))
    elseif not known then
        tree:add(f.data, tvb(3, len - 3)) -- another layout: nothing after the version is known
    end
    local seq = tvb(24, 8):uint64()
    local epoch = tvb(16, 8):uint64()
    local name = TYPES[kind] or ("type " .. kind)
    if reason then
        local where = known and (" seq=" .. tostring(seq)) or ""
        pinfo.cols.info:set("malformed " .. (known and name or "datagram") .. " (" .. reason .. ")" .. where)
    else
        local extra = ""
        if kind == STATE and bit.band(flags, 1) ~= 0 then extra = extra .. " BRAKING" end
        if kind == STATE and bit.band(flags, 2) ~= 0 then extra = extra .. " CLAMPED" end
        local e = (kind == STATE and " echo=" or " epoch=") .. short_hex(epoch)
        pinfo.cols.info:set("v" .. version .. " " .. info .. " seq=" .. tostring(seq) .. e .. extra)
    end
    return len
end

local function heuristic(tvb, pinfo, root)
    if tvb:len() < 3 or tvb(0, 2):bytes():tohex() ~= "4E50" then return false end
    local version = tvb(2, 1):uint()
    if version < 1 or version > 15 then return false end
    npcs.dissector(tvb, pinfo, root)
    pinfo.conversation = npcs
    return true
end

npcs:register_heuristic("udp", heuristic)
DissectorTable.get("udp.port"):add_for_decode_as(npcs)
