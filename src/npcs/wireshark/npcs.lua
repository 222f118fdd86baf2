-- Wireshark dissector for npcs's plant and controller datagrams (docs/protocol.md).
--
-- Load it with `tshark -X lua_script:$(npcs wireshark --path) ...`, or copy it into a Lua
-- plugins folder (`npcs wireshark --install`). It finds npcs datagrams on any UDP port by their
-- magic "NP" (heuristic), or on a port chosen with Decode As.
--
-- Protocol version 1: a 24-byte header, a state or control payload, and an HMAC-SHA256 tag
-- over header and payload (absent on an --insecure link). Every field is shown; the tag is
-- shown, not verified (that needs the key). A datagram that the npcs receiver would reject
-- for its form is flagged as malformed, with the receiver's reason (npcs.malformed.reason),
-- checked in the receiver's order: short, magic, version, length, type, reserved, shape,
-- range, nonfinite.

local npcs = Proto("npcs", "npcs networked predictive control")

local TYPES = { [1] = "state", [2] = "control" }
local HEADER, TAG = 24, 32
local MAX_AXES, MAX_COUNT = 6, 4096
local MAX_TICK = UInt64(0, 0x40000000) -- 2^62

local f = npcs.fields
f.magic = ProtoField.string("npcs.magic", "Magic")
f.version = ProtoField.uint8("npcs.version", "Version")
f.type = ProtoField.uint8("npcs.type", "Type", base.DEC, TYPES)
f.flags = ProtoField.uint16("npcs.flags", "Flags", base.HEX)
f.braking = ProtoField.bool("npcs.flags.braking", "Plant braking", 16, nil, 0x0001)
f.clamped = ProtoField.bool("npcs.flags.clamped", "Last input clamped", 16, nil, 0x0002)
f.length = ProtoField.uint16("npcs.length", "Payload length")
f.session = ProtoField.uint64("npcs.session", "Session", base.HEX)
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
f.mac = ProtoField.bytes("npcs.mac", "HMAC-SHA256 tag")
f.mac_status = ProtoField.string("npcs.mac.status", "Tag status")
f.reason = ProtoField.string("npcs.malformed.reason", "Rejected by the receiver as")

local e_malformed = ProtoExpert.new("npcs.malformed", "Malformed npcs datagram", expert.group.MALFORMED, expert.severity.ERROR)
local e_tag = ProtoExpert.new("npcs.mac.unverified", "Tag not verified (needs the key)", expert.group.SECURITY, expert.severity.NOTE)
local e_insecure = ProtoExpert.new("npcs.mac.absent", "No tag: an --insecure link", expert.group.SECURITY, expert.severity.WARN)
npcs.experts = { e_malformed, e_tag, e_insecure }

local function malformed(tree, reason, text)
    tree:add(f.reason, reason):set_generated()
    tree:add_proto_expert_info(e_malformed, reason .. ": " .. text)
    return reason
end

local function finite(x)
    return x == x and x ~= math.huge and x ~= -math.huge
end

-- the doubles from offset `off`, `n` of them; returns false if one is not finite
local function doubles(tvb, tree, field, off, n, prefix)
    local ok = true
    for i = 0, n - 1 do
        local r = tvb(off + 8 * i, 8)
        local v = r:float()
        local item = tree:add(field, r)
        if prefix then item:prepend_text(prefix) end
        if not finite(v) then ok = false end
    end
    return ok
end

local function dissect_state(tvb, tree, off, plen)
    if plen < 28 then return malformed(tree, "length", "state payload shorter than 28 bytes") end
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
    if n < 1 or n > MAX_AXES then return malformed(tree, "shape", "axes " .. n .. " (1.." .. MAX_AXES .. ")") end
    if plen ~= 28 + 32 * n then
        return malformed(tree, "length", "state payload of " .. plen .. " bytes for " .. n .. " axes")
    end
    if tick >= MAX_TICK or ans < Int64(-1) or ans >= Int64(0, 0x40000000) or arr < Int64(-1) or arr >= Int64(0, 0x40000000) then
        return malformed(tree, "range", "tick out of range")
    end
    local ok = true
    for a = 0, n - 1 do
        local base = off + 28 + 32 * a
        local at = tree:add(f.axis, tvb(base, 32), a)
        at:set_text("Axis " .. a)
        ok = doubles(tvb, at, f.y1, base, 1) and ok
        ok = doubles(tvb, at, f.y2, base + 8, 1) and ok
        ok = doubles(tvb, at, f.y2_prev, base + 16, 1) and ok
        ok = doubles(tvb, at, f.u_prev, base + 24, 1) and ok
    end
    if not ok then return malformed(tree, "nonfinite", "a value is NaN or infinite") end
    return nil, "state tick=" .. tostring(tick) .. " axes=" .. n
end

local function dissect_control(tvb, tree, off, plen)
    if plen < 20 then return malformed(tree, "length", "control payload shorter than 20 bytes") end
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
    if n < 1 or n > MAX_AXES or c < 1 or c > MAX_COUNT then
        return malformed(tree, "shape", "axes " .. n .. ", values " .. c)
    end
    if plen ~= 20 + 8 * n * c then
        return malformed(tree, "length", "control payload of " .. plen .. " bytes for " .. n .. " x " .. c .. " values")
    end
    if answer >= MAX_TICK or start >= MAX_TICK then return malformed(tree, "range", "tick out of range") end
    local ok = true
    for a = 0, n - 1 do
        local base = off + 20 + 8 * c * a
        local at = tree:add(f.axis, tvb(base, 8 * c), a)
        at:set_text("Axis " .. a .. ": " .. c .. " values")
        ok = doubles(tvb, at, f.value, base, c) and ok
    end
    if not ok then return malformed(tree, "nonfinite", "a value is NaN or infinite") end
    return nil, "control answers=" .. tostring(answer) .. " start=" .. tostring(start) .. " values=" .. n .. "x" .. c
end

function npcs.dissector(tvb, pinfo, root)
    local len = tvb:len()
    pinfo.cols.protocol = "NPCS"
    local tree = root:add(npcs, tvb())
    if len < HEADER then
        malformed(tree, "short", len .. " bytes, the header alone is 24")
        pinfo.cols.info:set("malformed (short)")
        return len
    end
    tree:add(f.magic, tvb(0, 2))
    tree:add(f.version, tvb(2, 1))
    tree:add(f.type, tvb(3, 1))
    local ft = tree:add(f.flags, tvb(4, 2))
    ft:add(f.braking, tvb(4, 2))
    ft:add(f.clamped, tvb(4, 2))
    tree:add(f.length, tvb(6, 2))
    tree:add(f.session, tvb(8, 8))
    tree:add(f.seq, tvb(16, 8))
    local version = tvb(2, 1):uint()
    local kind = tvb(3, 1):uint()
    local plen = tvb(6, 2):uint()
    local seq = tvb(16, 8):uint64()
    -- the tag: present when the datagram is exactly 32 bytes longer than header and payload
    local body = len
    if len == HEADER + plen + TAG then body = len - TAG end
    local reason, info
    if tvb(0, 2):string() ~= "NP" then
        reason = malformed(tree, "magic", "not 'NP'")
    elseif version ~= 1 then
        reason = malformed(tree, "version", "version " .. version .. " is not described (this dissector knows 1)")
    elseif plen ~= body - HEADER then
        reason = malformed(tree, "length", "header says " .. plen .. " payload bytes, the datagram has " .. (len - HEADER)
            .. " after the header (" .. (len - HEADER - TAG) .. " with a tag)")
    elseif kind == 1 then
        reason, info = dissect_state(tvb, tree, HEADER, plen)
    elseif kind == 2 then
        reason, info = dissect_control(tvb, tree, HEADER, plen)
    else
        reason = malformed(tree, "type", "type " .. kind)
    end
    if body ~= len then
        tree:add(f.mac, tvb(body, TAG))
        tree:add(f.mac_status, "present, not verified (needs the key)"):set_generated()
        tree:add_proto_expert_info(e_tag)
    elseif len == HEADER + plen then
        tree:add(f.mac_status, "absent (an --insecure link)"):set_generated()
        tree:add_proto_expert_info(e_insecure)
    end
    local name = TYPES[kind] or ("type " .. kind)
    if reason then
        pinfo.cols.info:set("malformed " .. name .. " (" .. reason .. ") seq=" .. tostring(seq))
    else
        local flags = tvb(4, 2):uint()
        local extra = ""
        if kind == 1 and bit.band(flags, 1) ~= 0 then extra = extra .. " BRAKING" end
        if kind == 1 and bit.band(flags, 2) ~= 0 then extra = extra .. " CLAMPED" end
        pinfo.cols.info:set(info .. " seq=" .. tostring(seq) .. extra)
    end
    return len
end

local function heuristic(tvb, pinfo, root)
    if tvb:len() < 3 or tvb(0, 2):string() ~= "NP" then return false end
    local version = tvb(2, 1):uint()
    if version < 1 or version > 15 then return false end
    npcs.dissector(tvb, pinfo, root)
    pinfo.conversation = npcs
    return true
end

npcs:register_heuristic("udp", heuristic)
DissectorTable.get("udp.port"):add_for_decode_as(npcs)
