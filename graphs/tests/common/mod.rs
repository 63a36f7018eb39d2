//! Shared helpers of the graphs integration tests: host arrays, running a traced graph.
#![allow(dead_code)]

use graphs::pjrt::{Client, DeviceBuffer};
use graphs::{Aval, DType, Graph, Tensor};

/// A host tensor with values held as f64 (exact for every dtype used in tests).
#[derive(Clone, Debug)]
pub struct Host {
    pub dtype: DType,
    pub shape: Vec<usize>,
    pub data: Vec<f64>,
}

impl Host {
    pub fn new(dtype: DType, shape: &[usize], data: Vec<f64>) -> Host {
        assert_eq!(shape.iter().product::<usize>(), data.len());
        Host { dtype, shape: shape.to_vec(), data }
    }
    pub fn aval(&self) -> Aval {
        Aval::new(self.dtype, &self.shape)
    }
    pub fn to_device(&self, c: &Client) -> DeviceBuffer {
        let d = &self.data;
        match self.dtype {
            DType::F32 => c.buffer(&d.iter().map(|&x| x as f32).collect::<Vec<_>>(), &self.shape),
            DType::F64 => c.buffer(d, &self.shape),
            DType::I32 => c.buffer(&d.iter().map(|&x| x as i32).collect::<Vec<_>>(), &self.shape),
            DType::U32 => c.buffer(&d.iter().map(|&x| x as u32).collect::<Vec<_>>(), &self.shape),
            DType::U64 => c.buffer(&d.iter().map(|&x| x as u64).collect::<Vec<_>>(), &self.shape),
            DType::Bool => c.buffer(&d.iter().map(|&x| x != 0.0).collect::<Vec<_>>(), &self.shape),
            DType::BF16 => panic!("bf16 has no host element type: convert inside the program"),
        }
        .unwrap()
    }
    pub fn from_device(b: &DeviceBuffer) -> Host {
        let a = b.aval().clone();
        let data: Vec<f64> = match a.dtype {
            DType::F32 => b.to_host::<f32>().unwrap().into_iter().map(f64::from).collect(),
            DType::F64 => b.to_host::<f64>().unwrap(),
            DType::I32 => b.to_host::<i32>().unwrap().into_iter().map(f64::from).collect(),
            DType::U32 => b.to_host::<u32>().unwrap().into_iter().map(f64::from).collect(),
            DType::U64 => b.to_host::<u64>().unwrap().into_iter().map(|x| x as f64).collect(),
            DType::Bool => b.to_host::<bool>().unwrap().into_iter().map(|x| x as u8 as f64).collect(),
            DType::BF16 => b
                .to_host_bytes()
                .unwrap()
                .chunks(2)
                .map(|h| f32::from_bits((u16::from_le_bytes([h[0], h[1]]) as u32) << 16) as f64)
                .collect(),
        };
        Host { dtype: a.dtype, shape: a.shape, data }
    }
}

pub fn client() -> Client {
    Client::cpu().expect("the CPU PJRT plugin loads (run scripts/setup)")
}

/// Trace `f` over inputs with the avals of `inputs`, compile, run, return the outputs.
pub fn run(c: &Client, inputs: &[Host], f: impl Fn(&Graph, &[Tensor]) -> Vec<Tensor>) -> Vec<Host> {
    let g = Graph::new();
    let ins: Vec<Tensor> = inputs.iter().map(|h| g.input_aval(&h.aval())).collect();
    let outs = f(&g, &ins);
    let exe = graphs::jit::compile(c, &g, &outs, &[]).unwrap();
    let bufs: Vec<DeviceBuffer> = inputs.iter().map(|h| h.to_device(c)).collect();
    let refs: Vec<&DeviceBuffer> = bufs.iter().collect();
    exe.execute_borrowed(&refs).unwrap().iter().map(Host::from_device).collect()
}

/// A small deterministic generator (xorshift) for test inputs.
pub struct Rng(pub u64);
impl Rng {
    pub fn next_f64(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.next_f64()
    }
}
