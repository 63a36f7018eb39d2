use super::*;

/// Every transpose form against the host product, with inputs exact in bf16 (multiples of
/// 1/8 below 1), so both operand dtypes must give the exact product.
#[test]
fn strided_matmul_against_the_host_product() {
    dnnl().unwrap();
    let (m, k, n) = (5usize, 7usize, 3usize);
    let av: Vec<f32> = (0..m * k).map(|i| ((i * 7 % 11) as f32 - 5.0) / 8.0).collect();
    let bv: Vec<f32> = (0..k * n).map(|i| ((i * 5 % 13) as f32 - 6.0) / 8.0).collect();
    let dtypes: &[bool] = if bf16_supported() { &[false, true] } else { &[false] };
    for &bf16 in dtypes {
        for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
            // A stored k x m when transposed, B n x k.
            let a: Vec<f32> = if ta { (0..k * m).map(|i| av[(i % m) * k + i / m]).collect() } else { av.clone() };
            let b: Vec<f32> = if tb { (0..n * k).map(|i| bv[(i % k) * n + i / k]).collect() } else { bv.clone() };
            let mut a16: Vec<u16> = a.iter().map(|x| (x.to_bits() >> 16) as u16).collect();
            let mut b16: Vec<u16> = b.iter().map(|x| (x.to_bits() >> 16) as u16).collect();
            let (mut a32, mut b32) = (a, b);
            let mut c = vec![0f32; m * n];
            let p = Problem { batch: 0, m: m as i64, k: k as i64, n: n as i64, transpose_a: ta, transpose_b: tb, bf16 };
            let (pa, pb) = if bf16 {
                (a16.as_mut_ptr() as *mut c_void, b16.as_mut_ptr() as *mut c_void)
            } else {
                (a32.as_mut_ptr() as *mut c_void, b32.as_mut_ptr() as *mut c_void)
            };
            // SAFETY: the buffers have the sizes p implies.
            unsafe { run(&p, pa, pb, c.as_mut_ptr() as *mut c_void) }.unwrap();
            for i in 0..m {
                for j in 0..n {
                    let want: f32 = (0..k).map(|l| av[i * k + l] * bv[l * n + j]).sum();
                    assert_eq!(c[i * n + j], want, "bf16 {bf16} ta {ta} tb {tb} ({i}, {j})");
                }
            }
        }
    }
}
