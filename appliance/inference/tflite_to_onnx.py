"""TFLite flatbuffer -> ONNX, for the operators of the MediaPipe models the appliance ships.

Written for ``pose_detection``, ``pose_landmark_full``, ``palm_detection_full``,
``hand_landmark_full``, ``face_detection_short_range`` and ``face_landmark`` of the
``mediapipe==0.10.21`` wheel; an operator outside :data:`SUPPORTED` stops the conversion with
its name. The ONNX graph is NCHW: every rank-4 TFLite tensor (NHWC) becomes an NCHW tensor,
the image input is ``(batch, 3, H, W)`` float32 with a dynamic batch axis, rank-4 outputs are
NCHW, others keep their TFLite layout with the batch axis dynamic.

Constants: weights stored as float16 behind ``DEQUANTIZE`` and sparse weights behind
``DENSIFY`` (pose_detection has 38) are folded into dense float32 initializers. Their values
are read from the reference interpreter (``ai_edge_litert``, with every tensor preserved), so
the sparse format does not have to be decoded here. Each use of a constant gets its own
initializer in the layout that use needs (a constant shared by several ops is no problem).
``DEPTH_TO_SPACE`` (the operator the person detector needs and tflite2onnx lacks) maps to
ONNX ``DepthToSpace`` in DCR mode, which is TFLite's NHWC order seen in NCHW.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

SUPPORTED = ("ADD", "CONCATENATION", "CONV_2D", "DENSIFY", "DEPTH_TO_SPACE", "DEPTHWISE_CONV_2D", "DEQUANTIZE",
             "FULLY_CONNECTED", "LOGISTIC", "MAX_POOL_2D", "MEAN", "PAD", "PRELU", "RELU", "RESHAPE",
             "RESIZE_BILINEAR")
#: ONNX opset of the written models.
OPSET = 13
_NHWC_TO_NCHW = (0, 3, 1, 2)
_NCHW_TO_NHWC = (0, 2, 3, 1)


class ConversionError(RuntimeError):
    """A model uses something this converter does not handle (the message names it)."""


def _schema():
    from ai_edge_litert import schema_py_generated as S

    return S


def _folded_constants(path: Path, op_names: list[str], model) -> dict[int, np.ndarray]:
    """Values of the outputs of DEQUANTIZE / DENSIFY ops, computed by the reference interpreter."""
    from ai_edge_litert.interpreter import Interpreter, OpResolverType

    g = model.subgraphs[0]
    wanted = [op.outputs[0] for op, name in zip(g.operators, op_names) if name in ("DEQUANTIZE", "DENSIFY")]
    if not wanted:
        return {}
    # without the XNNPACK delegate: it folds DEQUANTIZE into its own kernels and leaves the
    # preserved output tensors empty
    it = Interpreter(model_path=str(path), experimental_preserve_all_tensors=True, num_threads=1,
                     experimental_op_resolver_type=OpResolverType.BUILTIN_WITHOUT_DEFAULT_DELEGATES)
    it.allocate_tensors()
    for d in it.get_input_details():
        it.set_tensor(d["index"], np.zeros(d["shape"], d["dtype"]))
    it.invoke()
    return {int(t): np.array(it.get_tensor(int(t))).astype(np.float32) for t in wanted}


class _Graph:
    def __init__(self):
        from onnx import helper

        self.h = helper
        self.nodes, self.inits = [], []
        self._n = 0

    def name(self, base: str) -> str:
        self._n += 1
        return f"{base}__{self._n}"

    def const(self, value: np.ndarray, base: str = "c") -> str:
        from onnx import numpy_helper

        n = self.name(base)
        self.inits.append(numpy_helper.from_array(np.ascontiguousarray(value), n))
        return n

    def node(self, op: str, inputs: list[str], outputs: list[str] | None = None, **attrs) -> str:
        outputs = outputs or [self.name(op.lower())]
        self.nodes.append(self.h.make_node(op, inputs, outputs, name=self.name("n_" + op), **attrs))
        return outputs[0]


def _same_pads(in_hw, k_hw, s_hw, d_hw) -> list[int]:
    """TFLite SAME padding as ONNX pads [top, left, bottom, right]."""
    pads_begin, pads_end = [], []
    for i, k, s, d in zip(in_hw, k_hw, s_hw, d_hw):
        ke = (k - 1) * d + 1
        out = -(-i // s)
        total = max((out - 1) * s + ke - i, 0)
        pads_begin.append(total // 2)
        pads_end.append(total - total // 2)
    return pads_begin + pads_end


#: Version of what :func:`convert` writes, recorded per model in the manifest: ``appliance
#: models install`` converts a model again when it differs (1: the first converter; 2: PRelu as
#: depthwise convolutions, :func:`_prelu_as_convs`).
CONVERTER_VERSION = 2


def _prelu_as_convs(G: "_Graph", x: str, slope: np.ndarray) -> str:
    """PRelu with a per-channel slope s on an NCHW tensor, as ``s * x + (1 - s) * relu(x)``:
    two depthwise 1x1 convolutions and a Relu, which ONNX Runtime's CPU kernels run in their
    blocked (NCHWc) layout. ONNX Runtime's own PRelu leaves that layout (a reorder before and
    after each one) and took ~65 % of the face mesh's time; this form is ~2.3x faster on the
    whole model, the same outputs to float rounding (tests/test_tflite_convert.py)."""
    c = len(slope)
    a = G.node("Conv", [x, G.const(slope.reshape(c, 1, 1, 1), "w")], kernel_shape=[1, 1], group=c)
    b = G.node("Conv", [G.node("Relu", [x]), G.const((1.0 - slope).reshape(c, 1, 1, 1), "w")],
               kernel_shape=[1, 1], group=c)
    return G.node("Add", [a, b])


def convert(tflite_path: str | Path, onnx_path: str | Path, drop_outputs: tuple[str, ...] = ()) -> dict:
    """Convert one ``.tflite`` file; returns {inputs, outputs} with their ONNX shapes.

    ``drop_outputs``: output names left out of the ONNX model, with every node and constant
    only they need (a head the appliance never reads costs its compute on every run: BlazePose's
    256x256 segmentation decoder is ~30 % of ``pose_landmark_full``). An unknown name is a
    ConversionError. Raises ConversionError naming an unsupported operator or option.
    """
    import onnx
    from onnx import TensorProto

    S = _schema()
    path = Path(tflite_path)
    model = S.ModelT.InitFromPackedBuf(path.read_bytes(), 0)
    if len(model.subgraphs) != 1:
        raise ConversionError(f"{path.name}: {len(model.subgraphs)} subgraphs (one expected)")
    g = model.subgraphs[0]
    op_by_code = {v: k for k, v in S.BuiltinOperator.__dict__.items() if not k.startswith("_")}
    op_names = []
    for op in g.operators:
        oc = model.operatorCodes[op.opcodeIndex]
        code = max(oc.builtinCode, oc.deprecatedBuiltinCode)
        name = op_by_code.get(code, str(code))
        if name not in SUPPORTED:
            raise ConversionError(f"{path.name}: operator {name} is not supported (supported: {', '.join(SUPPORTED)})")
        op_names.append(name)
    tensors = g.tensors
    shape = [tuple(int(d) for d in (t.shape if t.shape is not None else ())) for t in tensors]
    consts: dict[int, np.ndarray] = {}
    np_type = {S.TensorType.FLOAT32: np.float32, S.TensorType.FLOAT16: np.float16, S.TensorType.INT32: np.int32,
               S.TensorType.INT64: np.int64}
    for i, t in enumerate(tensors):
        buf = model.buffers[t.buffer].data if t.buffer < len(model.buffers) else None
        if buf is not None and len(buf) and t.sparsity is None:
            if t.type not in np_type:
                raise ConversionError(f"{path.name}: constant {t.name!r} of unsupported type {t.type}")
            consts[i] = np.frombuffer(bytes(np.asarray(buf, np.uint8)), np_type[t.type]).reshape(shape[i])
    consts.update(_folded_constants(path, op_names, model))

    G = _Graph()
    names = {}          # tflite tensor index -> ONNX value name (NCHW when rank 4)

    def tname(i: int) -> str:
        return tensors[i].name.decode() if isinstance(tensors[i].name, bytes) else str(tensors[i].name)

    def val(i: int) -> str:
        if i in names:
            return names[i]
        if i in consts:
            c = consts[i]
            if c.ndim == 4:
                c = c.transpose(_NHWC_TO_NCHW)
            return G.const(c.astype(np.float32) if c.dtype == np.float16 else c, "k")
        raise ConversionError(f"{path.name}: tensor {tname(i)!r} used before it is produced")

    def chan_const(i: int, other_rank: int) -> str:
        """A constant operand broadcast against a rank-4 NCHW tensor."""
        c = consts[i].astype(np.float32)
        if other_rank == 4:
            if c.ndim == 4:
                c = c.transpose(_NHWC_TO_NCHW)
            elif c.ndim in (1, 3):
                c = c.reshape(-1)[:, None, None] if c.size > 1 else c.reshape(())
            elif c.ndim == 0:
                pass
            else:
                raise ConversionError(f"{path.name}: constant {tname(i)!r} of shape {c.shape} cannot broadcast on NCHW")
        return G.const(c, "k")

    def activation(x: str, act: int) -> str:
        A = S.ActivationFunctionType
        if act == A.NONE:
            return x
        if act == A.RELU:
            return G.node("Relu", [x])
        if act == A.RELU6:
            return G.node("Clip", [x, G.const(np.float32(0)), G.const(np.float32(6))])
        if act == A.RELU_N1_TO_1:
            return G.node("Clip", [x, G.const(np.float32(-1)), G.const(np.float32(1))])
        if act == A.TANH:
            return G.node("Tanh", [x])
        raise ConversionError(f"{path.name}: fused activation {act} is not supported")

    def out(op, x: str) -> None:
        names[op.outputs[0]] = x

    in_idx = g.inputs[0]
    if len(g.inputs) != 1 or len(shape[in_idx]) != 4:
        raise ConversionError(f"{path.name}: one NHWC image input expected, got {[shape[i] for i in g.inputs]}")
    n_, h_, w_, c_ = shape[in_idx]
    names[in_idx] = "image"
    for op, name in zip(g.operators, op_names):
        o = op.builtinOptions
        ins = list(op.inputs)
        oshape = shape[op.outputs[0]]
        if name in ("DEQUANTIZE", "DENSIFY"):
            if op.outputs[0] not in consts:
                raise ConversionError(f"{path.name}: {name} of a non-constant tensor")
            continue
        if name in ("CONV_2D", "DEPTHWISE_CONV_2D"):
            wt = consts[ins[1]].astype(np.float32)
            x = val(ins[0])
            ih, iw = shape[ins[0]][1:3]
            kh, kw = wt.shape[1:3]
            if name == "CONV_2D":
                w = wt.transpose(0, 3, 1, 2)               # O, kh, kw, I -> O, I, kh, kw
                group = 1
            else:
                cin = shape[ins[0]][3]
                if wt.shape[3] != cin * max(o.depthMultiplier, 1):
                    raise ConversionError(f"{path.name}: depthwise weights {wt.shape} for {cin} channels")
                w = wt.transpose(3, 0, 1, 2)               # 1, kh, kw, C*m -> C*m, 1, kh, kw
                group = cin
            strides = [o.strideH, o.strideW]
            dil = [o.dilationHFactor or 1, o.dilationWFactor or 1]
            pads = _same_pads((ih, iw), (kh, kw), strides, dil) if o.padding == S.Padding.SAME else [0, 0, 0, 0]
            inputs = [x, G.const(w, "w")]
            if len(ins) > 2 and ins[2] >= 0:
                inputs.append(G.const(consts[ins[2]].astype(np.float32).reshape(-1), "b"))
            y = G.node("Conv", inputs, kernel_shape=[int(kh), int(kw)], strides=strides, dilations=dil, pads=pads,
                       group=int(group))
            out(op, activation(y, o.fusedActivationFunction))
        elif name == "MAX_POOL_2D":
            ih, iw = shape[ins[0]][1:3]
            k, s = [o.filterHeight, o.filterWidth], [o.strideH, o.strideW]
            pads = _same_pads((ih, iw), k, s, (1, 1)) if o.padding == S.Padding.SAME else [0, 0, 0, 0]
            y = G.node("MaxPool", [val(ins[0])], kernel_shape=k, strides=s, pads=pads)
            out(op, activation(y, o.fusedActivationFunction))
        elif name == "ADD":
            ranks = [len(shape[i]) for i in ins]
            a = chan_const(ins[0], ranks[1]) if ins[0] in consts else val(ins[0])
            b = chan_const(ins[1], ranks[0]) if ins[1] in consts else val(ins[1])
            out(op, activation(G.node("Add", [a, b]), o.fusedActivationFunction))
        elif name == "RELU":
            out(op, G.node("Relu", [val(ins[0])]))
        elif name == "LOGISTIC":
            out(op, G.node("Sigmoid", [val(ins[0])]))
        elif name == "PRELU":
            rank = len(shape[ins[0]])
            slope = consts.get(ins[1])
            if rank == 4 and slope is not None and slope.size == shape[ins[0]][3]:
                out(op, _prelu_as_convs(G, val(ins[0]), slope.astype(np.float32).reshape(-1)))
            else:
                out(op, G.node("PRelu", [val(ins[0]), chan_const(ins[1], rank)]))
        elif name == "PAD":
            p = consts[ins[1]].astype(np.int64).reshape(-1, 2)
            if len(p) == 4:
                p = p[list(_NHWC_TO_NCHW)]
            pads = np.concatenate([p[:, 0], p[:, 1]]).astype(np.int64)
            out(op, G.node("Pad", [val(ins[0]), G.const(pads, "pads")], mode="constant"))
        elif name == "RESIZE_BILINEAR":
            ih, iw = shape[ins[0]][1:3]
            nh, nw = (int(v) for v in consts[ins[1]].reshape(-1))
            mode = "align_corners" if o.alignCorners else ("half_pixel" if o.halfPixelCenters else "asymmetric")
            scales = np.array([1.0, 1.0, nh / ih, nw / iw], np.float32)
            out(op, G.node("Resize", [val(ins[0]), "", G.const(scales, "scales")], mode="linear",
                           coordinate_transformation_mode=mode))
        elif name == "DEPTH_TO_SPACE":
            out(op, G.node("DepthToSpace", [val(ins[0])], blocksize=int(o.blockSize), mode="DCR"))
        elif name == "CONCATENATION":
            rank = len(oshape)
            axis = o.axis % rank
            if rank == 4:
                axis = _NHWC_TO_NCHW.index(axis)
            y = G.node("Concat", [val(i) for i in ins], axis=int(axis))
            out(op, activation(y, o.fusedActivationFunction))
        elif name in ("RESHAPE", "FULLY_CONNECTED", "MEAN"):
            x = val(ins[0])
            if len(shape[ins[0]]) == 4:              # back to TFLite's NHWC order first
                x = G.node("Transpose", [x], perm=list(_NCHW_TO_NHWC))
            if name == "RESHAPE":
                new = list(oshape)
                new[0] = -1                           # the dynamic batch axis
                y = G.node("Reshape", [x, G.const(np.array(new, np.int64), "shape")])
                if len(oshape) == 4:
                    y = G.node("Transpose", [y], perm=list(_NHWC_TO_NCHW))
                out(op, y)
            elif name == "FULLY_CONNECTED":
                wt = consts[ins[1]].astype(np.float32)            # (O, I)
                x2 = G.node("Reshape", [x, G.const(np.array([-1, wt.shape[1]], np.int64), "shape")])
                inputs = [x2, G.const(wt, "w")]
                if len(ins) > 2 and ins[2] >= 0:
                    inputs.append(G.const(consts[ins[2]].astype(np.float32).reshape(-1), "b"))
                y = G.node("Gemm", inputs, transB=1)
                y = activation(y, o.fusedActivationFunction)
                if len(oshape) != 2:
                    new = list(oshape)
                    new[0] = -1
                    y = G.node("Reshape", [y, G.const(np.array(new, np.int64), "shape")])
                out(op, y)
            else:
                axes = [int(a) % len(shape[ins[0]]) for a in consts[ins[1]].reshape(-1)]
                y = G.node("ReduceMean", [x], axes=axes, keepdims=int(bool(o.keepDims)))
                if len(oshape) == 4:
                    y = G.node("Transpose", [y], perm=list(_NHWC_TO_NCHW))
                out(op, y)
        else:  # pragma: no cover - SUPPORTED and this chain agree
            raise ConversionError(f"{path.name}: operator {name} has no converter")

    def vinfo(nm: str, i: int | None, nchw: tuple) -> object:
        return onnx.helper.make_tensor_value_info(nm, TensorProto.FLOAT, ["batch", *nchw[1:]])

    outputs, out_info = [], {}
    unknown = set(drop_outputs) - {tname(i) for i in g.outputs}
    if unknown:
        raise ConversionError(f"{path.name}: no output named {sorted(unknown)} to drop "
                              f"(outputs: {[tname(i) for i in g.outputs]})")
    for i in g.outputs:
        s = shape[i]
        s_onnx = tuple(s[j] for j in _NHWC_TO_NCHW) if len(s) == 4 else s
        nm = tname(i)
        if nm in drop_outputs:
            continue
        G.node("Identity", [val(i)], [nm])
        outputs.append(vinfo(nm, i, s_onnx))
        out_info[nm] = [None, *s_onnx[1:]]
    nodes, inits = _live(G.nodes, G.inits, [o.name for o in outputs])
    graph = onnx.helper.make_graph(nodes, path.stem, [vinfo("image", None, (n_, c_, h_, w_))], outputs, inits)
    m = onnx.helper.make_model(graph, opset_imports=[onnx.helper.make_opsetid("", OPSET)],
                               producer_name="appliance.inference.tflite_to_onnx")
    m.ir_version = 8
    onnx.checker.check_model(m)
    Path(onnx_path).parent.mkdir(parents=True, exist_ok=True)
    onnx.save(m, str(onnx_path))
    return {"inputs": {"image": [None, c_, h_, w_]}, "outputs": out_info}


def _live(nodes: list, inits: list, outputs: list[str]) -> tuple[list, list]:
    """The nodes (in order) and initializers that the named outputs depend on."""
    needed = set(outputs)
    keep = []
    for n in reversed(nodes):
        if any(o in needed for o in n.output):
            keep.append(n)
            needed.update(n.input)
    return keep[::-1], [t for t in inits if t.name in needed]


def reference_outputs(tflite_path: str | Path, image_nhwc: np.ndarray) -> list[np.ndarray]:
    """Outputs of the original model in the reference interpreter (ai_edge_litert) for one
    (1, H, W, 3) float32 input, in the TFLite output order."""
    from ai_edge_litert.interpreter import Interpreter

    it = Interpreter(model_path=str(tflite_path), num_threads=1)
    it.allocate_tensors()
    it.set_tensor(it.get_input_details()[0]["index"], image_nhwc.astype(np.float32))
    it.invoke()
    return [np.array(it.get_tensor(d["index"])) for d in it.get_output_details()]
